"""Shared pieces of the physics tests: MuJoCo C throws and random states."""

from __future__ import annotations

import mujoco
import numpy as np

from ppt.sim.model import PhysicsConfig, build_mj_model
from ppt.sim.plane import PlaneDesign, plane_geometry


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
