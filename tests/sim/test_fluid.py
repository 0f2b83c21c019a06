"""ppt's fluid force against MuJoCo C's ``qfrc_fluid`` on many random states and designs.

Error measure: per state, ||qfrc_ppt - qfrc_C||_2 / ||qfrc_C||_2 over the 6 generalized
components; the test bounds the maximum over all states.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ppt.sim.fluid import fluid_qfrc
from ppt.sim.model import PhysicsConfig, build_fleet, build_mj_model
from ppt.sim.plane import sample_designs
from tests.helpers import random_states

DESIGNS, STATES_PER_DESIGN = 20, 50  # 1,000 states


def _max_relative_error(physics: PhysicsConfig, x64: bool, seed: int) -> float:
    with jax.enable_x64(x64):
        designs = sample_designs(jax.random.PRNGKey(seed), DESIGNS)
        fleet = build_fleet(designs, physics)
        qpos, qvel = random_states(np.random.default_rng(seed), DESIGNS * STATES_PER_DESIGN)
        reference = np.zeros_like(qvel)
        for i in range(DESIGNS):
            m = build_mj_model(designs[i], physics)
            d = mujoco.MjData(m)
            for k in range(i * STATES_PER_DESIGN, (i + 1) * STATES_PER_DESIGN):
                d.qpos[:], d.qvel[:] = qpos[k], qvel[k]
                mujoco.mj_forward(m, d)
                reference[k] = d.qfrc_fluid
        worlds = fleet.take(jnp.repeat(jnp.arange(DESIGNS), STATES_PER_DESIGN))
        ours = jax.jit(jax.vmap(fluid_qfrc, in_axes=(worlds.in_axes(), 0, 0)))(
            worlds, jnp.asarray(qpos), jnp.asarray(qvel)
        )
        err = np.linalg.norm(np.asarray(ours, np.float64) - reference, axis=1) / np.linalg.norm(reference, axis=1)
        assert np.all(np.isfinite(err))
        return float(err.max())


@pytest.mark.parametrize("x64, tolerance", [(True, 1e-5), (False, 1e-3)])
def test_ellipsoid_model_matches_mujoco(x64, tolerance):
    assert _max_relative_error(PhysicsConfig(), x64, seed=10) <= tolerance


def test_ellipsoid_model_matches_mujoco_in_wind_with_default_coefficients():
    physics = PhysicsConfig(
        wind=(1.5, -2.0, 0.5), blunt_drag=0.5, slender_drag=0.25, angular_drag=1.5, kutta_lift=1.0, magnus_lift=1.0
    )
    assert _max_relative_error(physics, True, seed=11) <= 1e-5


@pytest.mark.parametrize("x64, tolerance", [(True, 1e-5), (False, 1e-3)])
def test_inertia_box_model_matches_mujoco(x64, tolerance):
    physics = PhysicsConfig(fluid_model="inertia_box", wind=(0.5, 1.0, 0.0))
    assert _max_relative_error(physics, x64, seed=12) <= tolerance


def test_a_still_plane_in_still_air_feels_no_fluid_force():
    fleet = build_fleet(sample_designs(jax.random.PRNGKey(0), 1))
    world = fleet.take(jnp.array([0]))
    qpos = jnp.array([[0.0, 0.0, 3.0, 1.0, 0.0, 0.0, 0.0]])
    out = jax.vmap(fluid_qfrc, in_axes=(world.in_axes(), 0, 0))(world, qpos, jnp.zeros((1, 6)))
    np.testing.assert_array_equal(out, 0.0)


def test_fluid_force_has_finite_gradients_at_a_launch_without_spin():
    world = build_fleet(sample_designs(jax.random.PRNGKey(0), 1)).take(jnp.array([0]))
    qpos = jnp.array([[0.0, 0.0, 3.0, 1.0, 0.0, 0.0, 0.0]])
    qvel = jnp.array([[0.0, 8.0, 1.0, 0.0, 0.0, 0.0]])  # a launch: moving, not spinning

    def total(v):
        return jnp.sum(jax.vmap(fluid_qfrc, in_axes=(world.in_axes(), 0, 0))(world, qpos, v))

    grad = jax.grad(total)(qvel)
    assert np.all(np.isfinite(grad)) and np.any(grad != 0)
