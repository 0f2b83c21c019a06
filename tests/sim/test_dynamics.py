"""One physics step of ppt against MuJoCo C's mj_step, and MJX's pipeline against ppt's."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ppt.sim.dynamics import qacc, step_fn
from ppt.sim.model import PhysicsConfig, build_fleet, build_mj_model
from ppt.sim.plane import sample_designs
from tests.helpers import random_states

DESIGNS, STATES = 6, 20


def _per_world(fn, fleet, *args):
    return jax.jit(jax.vmap(fn, in_axes=(fleet.in_axes(), *[0] * len(args))))(fleet, *args)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_one_step_matches_mujoco_c_in_float64(integrator):
    with jax.enable_x64(True):
        physics = PhysicsConfig(integrator=integrator)
        designs = sample_designs(jax.random.PRNGKey(20), DESIGNS)
        worlds = build_fleet(designs, physics).take(jnp.repeat(jnp.arange(DESIGNS), STATES))
        qpos, qvel = random_states(np.random.default_rng(20), DESIGNS * STATES)
        ref_pos, ref_vel, ref_acc = np.zeros_like(qpos), np.zeros_like(qvel), np.zeros_like(qvel)
        models = [build_mj_model(designs[i], physics) for i in range(DESIGNS)]
        for k in range(DESIGNS * STATES):
            m = models[k // STATES]
            d = mujoco.MjData(m)
            d.qpos[:], d.qvel[:] = qpos[k], qvel[k]
            mujoco.mj_forward(m, d)
            ref_acc[k] = d.qacc
            mujoco.mj_step(m, d)
            ref_pos[k], ref_vel[k] = d.qpos, d.qvel
        acc = _per_world(qacc, worlds, jnp.asarray(qpos), jnp.asarray(qvel))
        np.testing.assert_allclose(acc, ref_acc, rtol=1e-9, atol=1e-9)
        new_pos, new_vel = _per_world(step_fn("freebody", integrator), worlds, (jnp.asarray(qpos), jnp.asarray(qvel)))
        np.testing.assert_allclose(new_pos, ref_pos, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(new_vel, ref_vel, rtol=1e-9, atol=1e-10)


def test_mjx_pipeline_with_injected_fluid_matches_freebody_step():
    physics = PhysicsConfig(integrator="euler", timestep=0.001)
    fleet = build_fleet(sample_designs(jax.random.PRNGKey(21), 4), physics)
    qpos, qvel = random_states(np.random.default_rng(21), 4)
    state = (jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
    ours = _per_world(step_fn("freebody", "euler"), fleet, state)
    theirs = _per_world(step_fn("mjx", "euler"), fleet, state)
    np.testing.assert_allclose(theirs[0], ours[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(theirs[1], ours[1], rtol=1e-4, atol=1e-4)


def test_bad_engine_choices_are_rejected():
    with pytest.raises(ValueError, match="engine"):
        step_fn("warp", "euler")
    with pytest.raises(ValueError, match="euler"):
        step_fn("mjx", "rk4")
