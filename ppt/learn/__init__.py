"""The learner: what is learned from the simulator's throws.

Read in the order the data flows: ``task`` (targets, actions and rewards over ``ppt.sim.throw``)
-> ``vae`` (a trajectory's latent) -> ``networks`` and ``sac`` (the agent) -> ``replay`` (the
stored throws and their histories) -> ``observation`` (what a state holds of the plane) ->
``relabel`` (actions as launches, stored throws aimed at new targets) -> ``bank`` (the estimator's
practice) -> ``updates`` (a training step's stages) -> ``evaluation`` (the planned throws) ->
``learner`` (the fused training step, ``make_train``), all configured by ``config.TrainConfig``.
Modules here import ``ppt.sim`` and each other, never the programs around them, and no two of them
import each other (``tests/test_layers.py``).
"""
