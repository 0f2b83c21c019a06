import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ppt.sim.model import PhysicsConfig, build_fleet, build_mj_model, to_mjcf
from ppt.sim.plane import sample_designs


def _float_fields(model) -> dict[str, np.ndarray]:
    """Every floating-point array of an ``MjModel`` and of its ``opt``, by name."""
    fields = {}
    for owner, prefix in ((model, ""), (model.opt, "opt.")):
        for name in dir(owner):
            value = getattr(owner, name) if not name.startswith("_") else None
            if isinstance(value, np.ndarray | float) and np.asarray(value).dtype.kind == "f":
                fields[prefix + name] = np.asarray(value)
    return fields


@pytest.mark.parametrize(
    "physics", [PhysicsConfig(), PhysicsConfig(integrator="euler", wind=(0.3, -1.1, 0.05), gravity=9.7)]
)
def test_mjcf_export_loads_in_plain_mujoco_as_the_same_model_and_flies_the_same(physics):
    """The XML round trip is the compiled model: every number of it (masses, inertias, poses, geom sizes,
    fluid coefficients, air, gravity, step) to ~1e-12 relative, and a throw that MuJoCo C flies from each
    lands on the same point (6 significant digits, the writer's own, moved landings by up to 6.9 mm)."""
    designs = sample_designs(jax.random.PRNGKey(3), 3)
    for design in (designs[i] for i in range(3)):  # indexed: a PlaneDesign has no end to iterate to
        ref = build_mj_model(design, physics)
        loaded = mujoco.MjModel.from_xml_string(to_mjcf(design, physics))
        want, got = _float_fields(ref), _float_fields(loaded)
        assert {"body_mass", "body_inertia", "body_iquat", "geom_size", "geom_pos", "geom_fluid", "opt.wind"} <= set(
            want
        )
        assert set(got) == set(want)
        for name, value in want.items():
            np.testing.assert_allclose(got[name], value, rtol=1e-12, atol=1e-300, err_msg=name)
        assert loaded.opt.integrator == ref.opt.integrator
        assert loaded.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
        qpos, qvel = [], []
        for model in (ref, loaded):
            data = mujoco.MjData(model)
            data.qpos[:] = [0.0, 0.0, 1.8, np.cos(0.1), np.sin(0.1), 0.0, 0.0]
            data.qvel[:] = [0.2, 6.0, 1.0, 0.5, -0.3, 0.2]
            for _ in range(300):  # 1.2 s of flight at 4 ms steps: climb, stall, glide
                mujoco.mj_step(model, data)
            qpos.append(data.qpos.copy())
            qvel.append(data.qvel.copy())
        np.testing.assert_allclose(qpos[1], qpos[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(qvel[1], qvel[0], rtol=0, atol=1e-12)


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
