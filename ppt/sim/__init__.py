"""The simulator: paper planes as MuJoCo bodies and their flight, with nothing learned.

Read in the order the data flows: ``plane`` (a design's geometry and mass points) -> ``model``
(MuJoCo models and the batched ``Fleet``) -> ``fluid`` (lift and drag on every panel) ->
``dynamics`` (one integration step; ``rotation`` holds the quaternion helpers) -> ``throw`` (a
launch flown to the ground, recorded as a trajectory). Nothing here imports ``ppt.learn`` or the
programs around them (``tests/test_layers.py``).
"""
