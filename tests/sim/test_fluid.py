"""ppt's fluid force against MuJoCo C's ``qfrc_fluid`` on many random states and designs.

Error measure: per state, ||qfrc_ppt - qfrc_C||_2 / ||qfrc_C||_2 over the 6 generalized
components; the test bounds the maximum over all states.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ppt.sim.fluid import _ellipsoid_local_force, fluid_qfrc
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


def test_an_edge_on_thin_plate_has_a_finite_float32_derivative():
    """A panel ellipsoid 0.5 mm thick moving almost in its own plane, as a stalled plane's panel
    does: MuJoCo's sum of (semi-axis products)^4 v^2 is near 3e-20 there, and a quotient's
    derivative by it squared it below float32's range, a NaN tangent that stopped forward-mode
    fits through such flights. The float32 derivative equals float64's."""
    ang, lin = [0.1004, -0.1579, -0.2663], [0.2149, 0.5543, -1.376e-4]
    size = [0.03608, 0.01412, 0.0005]
    coef = [1.0, 0.011, 0.01, 1.5, 1.0, 1.0, 1e-6, 1e-6, 1e-4, 1e-9, 1e-9, 1e-9]
    tangent = ([0.3, -0.2, 0.1], [0.1, -0.2, 0.05], [0.001, 0.0005, 1e-5])

    def derivative(dtype):
        as_array = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        force = lambda a, v, s: _ellipsoid_local_force(a, v, s, as_array(coef), as_array(1.204), as_array(1.81e-5))  # noqa: E731
        return jax.jit(lambda: jax.jvp(force, tuple(map(as_array, (ang, lin, size))), tuple(map(as_array, tangent))))()

    with jax.enable_x64(True):
        (_, f64), (_, df64) = derivative(jnp.float64)
        (_, f32), (_, df32) = derivative(jnp.float32)
    assert np.all(np.isfinite(np.asarray(df32))) and np.any(np.asarray(df64) != 0)
    np.testing.assert_allclose(
        np.asarray(df32), np.asarray(df64), rtol=1e-3, atol=1e-6 * np.abs(np.asarray(df64)).max()
    )
    np.testing.assert_allclose(np.asarray(f32), np.asarray(f64), rtol=1e-3, atol=1e-9)
