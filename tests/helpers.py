"""Shared pieces of the tests: MuJoCo C throws, random states and an untrained VAE."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ppt.learn import vae as vae_lib
from ppt.sim.model import PhysicsConfig, build_mj_model
from ppt.sim.plane import PlaneDesign, plane_geometry
from ppt.sim.throw import TRAJECTORY_FEATURES


def random_states(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(count, 7) qpos with unit quaternions and (count, 6) qvel at throwing speeds and spins."""
    quat = rng.normal(size=(count, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    qpos = np.concatenate([rng.uniform(-5, 5, (count, 3)), quat], axis=1)
    qvel = np.concatenate([rng.uniform(-12, 12, (count, 3)), rng.uniform(-25, 25, (count, 3))], axis=1)
    return qpos, qvel


def mujoco_throw(
    design: PlaneDesign, physics: PhysicsConfig, qpos: np.ndarray, qvel: np.ndarray, max_time: float = 6.0
):
    """MuJoCo C's flight of one plane to the ground: (landing point interpolated as ppt does, time)."""
    m = build_mj_model(design, physics)
    d = mujoco.MjData(m)
    corners = plane_geometry(design, physics.paper).surface_vertices
    d.qpos[:], d.qvel[:] = qpos, qvel
    mat = np.zeros(9)

    def lowest() -> float:
        mujoco.mju_quat2Mat(mat, d.qpos[3:7])
        return d.qpos[2] + (corners @ mat.reshape(3, 3).T)[:, 2].min()

    low, pos = lowest(), d.qpos[:3].copy()
    while d.time < max_time:
        mujoco.mj_step(m, d)
        new_low = lowest()
        if new_low <= 0:
            frac = low / (low - new_low)
            return pos + frac * (d.qpos[:3] - pos), d.time - m.opt.timestep * (1 - frac)
        low, pos = new_low, d.qpos[:3].copy()
    raise AssertionError("MuJoCo C's plane did not land")


def random_vae(config: vae_lib.VAEConfig, points: int) -> vae_lib.VAEState:
    """An untrained VAE of ``config``'s sizes for trajectories of ``points`` points, its normalization
    the identity: tests need its encoder, not its skill. Its weights are drawn with NumPy
    (``vae.init``'s initializer takes seconds to compile)."""
    trajectory = jnp.zeros((1, points, TRAJECTORY_FEATURES))
    like = jax.eval_shape(
        functools.partial(vae_lib.init, config=config), jax.random.PRNGKey(0), trajectory, trajectory[..., 0] > 0
    )
    rng = np.random.default_rng(0)
    draw = lambda x: rng.normal(0.0, 0.3, x.shape) if x.dtype.kind == "f" else np.zeros(x.shape)  # noqa: E731
    state = jax.tree.map(lambda x: jnp.asarray(draw(x), x.dtype), like)
    return state.replace(normalizer=vae_lib.Normalizer(jnp.zeros(TRAJECTORY_FEATURES), jnp.ones(TRAJECTORY_FEATURES)))
