import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ppt.sim.model import PhysicsConfig, build_fleet, build_mj_model, to_mjcf
from ppt.sim.plane import sample_designs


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


def test_fleet_batches_exactly_the_fields_that_differ_between_designs():
    designs = sample_designs(jax.random.PRNGKey(4), 5)
    fleet = build_fleet(designs)
    models = [build_mj_model(designs[i]) for i in range(5)]
    assert fleet.num_designs == 5
    assert {"body_mass", "body_inertia", "geom_pos", "geom_size"} <= set(fleet.batched_fields)
    for field in dataclasses.fields(fleet.model):
        value = getattr(fleet.model, field.name)
        if not isinstance(value, jax.Array) or field.name.startswith("opt"):
            continue
        per_design = np.stack([np.asarray(getattr(m, field.name)) for m in models])
        if field.name in fleet.batched_fields:  # one row per design, each its own MuJoCo model's
            assert not np.all(per_design == per_design[:1]), field.name
            np.testing.assert_allclose(value, per_design, rtol=1e-6, atol=1e-9, err_msg=field.name)
        elif per_design.shape[1:] == value.shape:  # shared: every design's model holds the same
            assert np.all(per_design == per_design[:1]), field.name
            np.testing.assert_allclose(value, per_design[0], rtol=1e-6, err_msg=field.name)
    sub = fleet.take(jnp.array([4, 0, 4]))
    assert sub.num_designs == 3
    np.testing.assert_array_equal(sub.model.body_mass[0], fleet.model.body_mass[4])
    np.testing.assert_array_equal(sub.geom_fluid[1], fleet.geom_fluid[0])
    axes = jax.tree.leaves(fleet.in_axes().model, is_leaf=lambda x: x is None)
    assert axes.count(0) == len(fleet.batched_fields)


def test_fleet_holds_the_air_and_integrator_once_and_mjx_adds_no_fluid_of_its_own():
    physics = PhysicsConfig(wind=(1.0, 0.0, 0.0), integrator="euler", timestep=0.002)
    fleet = build_fleet(sample_designs(jax.random.PRNGKey(5), 2), physics)
    assert float(fleet.model.opt.density) == pytest.approx(physics.density)
    assert float(fleet.model.opt.viscosity) == pytest.approx(physics.viscosity)
    np.testing.assert_allclose(fleet.model.opt.wind, physics.wind)
    assert fleet.integrator == "euler" and fleet.timestep == 0.002
    assert not fleet.model.opt._impl.has_fluid_params  # MJX's inertia box is compiled out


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
