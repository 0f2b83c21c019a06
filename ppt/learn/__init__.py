"""The learner: what is learned from the simulator's throws.

Read in the order the data flows: ``task`` (targets, actions and rewards over ``ppt.sim.throw``)
-> ``vae`` (a trajectory's latent) -> ``networks`` and ``sac`` (the agent) -> ``replay`` (the
stored throws and their histories) -> ``learner`` (the fused training step, ``make_train``), all
configured by ``config.TrainConfig``. Modules here import ``ppt.sim`` and each other, never the
programs around them (``tests/test_layers.py``).
"""
