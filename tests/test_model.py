import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ppt.model import PhysicsConfig, build_fleet, build_mj_model, to_mjcf
from ppt.plane import sample_designs


def test_mjcf_export_loads_in_plain_mujoco_and_is_the_same_model():
    design = sample_designs(jax.random.PRNGKey(3), 1)[0]
    ref = build_mj_model(design)
    loaded = mujoco.MjModel.from_xml_string(to_mjcf(design))
    for field in ("body_mass", "body_inertia", "geom_size", "geom_pos", "geom_fluid"):
        np.testing.assert_allclose(
            getattr(loaded, field), getattr(ref, field), rtol=1e-5, atol=1e-9, err_msg=field
        )  # XML keeps 6 digits
    assert loaded.opt.density == pytest.approx(1.204)
    assert loaded.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT


def test_fleet_batches_only_what_differs_between_designs():
    designs = sample_designs(jax.random.PRNGKey(4), 5)
    fleet = build_fleet(designs)
    assert fleet.num_designs == 5
    assert {"body_mass", "body_inertia", "geom_pos", "geom_size"} <= set(fleet.batched_fields)
    assert fleet.model.body_mass.shape == (5, 2)
    assert fleet.model.opt.gravity.shape == (3,)  # shared
    assert float(fleet.model.opt.density) == 0.0  # ppt applies the air, not MJX
    sub = fleet.take(jnp.array([4, 0, 4]))
    assert sub.num_designs == 3
    np.testing.assert_array_equal(sub.model.body_mass[0], fleet.model.body_mass[4])
    np.testing.assert_array_equal(sub.geom_fluid[1], fleet.geom_fluid[0])
    axes = jax.tree.leaves(fleet.in_axes().model, is_leaf=lambda x: x is None)
    assert axes.count(0) == len(fleet.batched_fields)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"fluid_model": "potential"}, "fluid_model"),
        ({"integrator": "implicitfast"}, "integrator"),
        ({"timestep": 0.0}, "timestep"),
        ({"blunt_drag": -1.0}, "blunt_drag"),
        ({"wind": (0.0, float("nan"), 0.0)}, "wind"),
    ],
)
def test_bad_physics_configs_are_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PhysicsConfig(**kwargs)
