"""One physics step of one plane, two ways, both matching MuJoCo C's ``mj_step``.

``freebody`` (default) writes the free rigid body's equations out: with the body frame at the COM
the joint-space inertia is block diagonal, M = diag(m I, I_body), and the bias force is gravity
plus w x (I w). This is what MuJoCo's CRB/RNE pipeline computes for this model, in a few dozen
flops, so XLA fuses a whole step into a handful of kernels. The integrators follow MuJoCo C
(``mj_Euler``: semi-implicit; ``mj_RungeKutta``: classic RK4 with the quaternion integrated on the
manifold), so a throw lands where MuJoCo C's does.

``mjx`` runs MJX's own ``mjx.step`` on the fleet's ``mjx.Model`` with ppt's fluid force as
``qfrc_applied``. It is the general path (any MJCF body tree) and a cross-check of ``freebody``;
``qfrc_applied`` stays fixed during a step, so it is exact for Euler only.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from mujoco import mjx

from ppt.sim.fluid import PLANE_BODY, fluid_qfrc
from ppt.sim.model import Fleet
from ppt.sim.rotation import mat_mul, mat_vec, quat_integrate, quat_to_mat

ENGINES = ("freebody", "mjx")
State = tuple[jax.Array, jax.Array]  # (qpos (7,), qvel (6,))


def qacc(world: Fleet, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """Free-joint acceleration (6,): world linear, body-frame angular (MuJoCo's d.qacc)."""
    m = world.model
    frc = fluid_qfrc(world, qpos, qvel)
    mass = m.body_mass[PLANE_BODY]
    principal = quat_to_mat(m.body_iquat[PLANE_BODY])  # body frame -> principal axes
    diag = m.body_inertia[PLANE_BODY]
    omega = qvel[3:6]
    # I = P diag P^T, so I w and I^-1 t are rotations and a diagonal scaling: no 3x3 solve.
    inertia = mat_mul(principal * diag, principal.T)
    inverse = mat_mul(principal / diag, principal.T)
    lin = m.opt.gravity + frc[:3] / mass
    ang = mat_vec(inverse, frc[3:6] - jnp.cross(omega, mat_vec(inertia, omega)))
    return jnp.concatenate([lin, ang])


def integrate_pos(qpos: jax.Array, vel: jax.Array, dt: jax.Array) -> jax.Array:
    """mj_integratePos for one free joint."""
    return jnp.concatenate([qpos[:3] + dt * vel[:3], quat_integrate(qpos[3:7], vel[3:6], dt)])


def euler_step(world: Fleet, state: State) -> State:
    """MuJoCo's semi-implicit Euler: velocity first, then position with the new velocity."""
    qpos, qvel = state
    dt = world.timestep
    qvel = qvel + dt * qacc(world, qpos, qvel)
    return integrate_pos(qpos, qvel, dt), qvel


_RK4_A = ((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0))
_RK4_B = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)


def rk4_step(world: Fleet, state: State) -> State:
    """MuJoCo's mj_RungeKutta(N=4): stages combine velocities and accelerations, then one
    manifold update of qpos with the combined velocity."""
    qpos0, qvel0 = state
    dt = world.timestep
    vels, accs = [qvel0], [qacc(world, qpos0, qvel0)]
    for weights in _RK4_A:
        dvel = sum(w * v for w, v in zip(weights, vels))
        dacc = sum(w * a for w, a in zip(weights, accs))
        qpos_i = integrate_pos(qpos0, dvel, dt)
        qvel_i = qvel0 + dt * dacc
        vels.append(qvel_i)
        accs.append(qacc(world, qpos_i, qvel_i))
    dvel = sum(w * v for w, v in zip(_RK4_B, vels))
    dacc = sum(w * a for w, a in zip(_RK4_B, accs))
    return integrate_pos(qpos0, dvel, dt), qvel0 + dt * dacc


def mjx_step(world: Fleet, state: State) -> State:
    """MJX's full pipeline with ppt's fluid force injected as ``qfrc_applied`` (Euler only)."""
    qpos, qvel = state
    model = world.model.tree_replace({"opt.timestep": world.timestep})
    d = mjx.make_data(model).replace(qpos=qpos, qvel=qvel, qfrc_applied=fluid_qfrc(world, qpos, qvel))
    d = mjx.step(model, d)
    return d.qpos, d.qvel


def step_fn(engine: str, integrator: str) -> Callable[[Fleet, State], State]:
    """The step of one world for an engine and integrator (validated here, before tracing)."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if engine == "mjx":
        if integrator != "euler":
            raise ValueError("engine 'mjx' injects the fluid force once per step: it needs integrator 'euler'")
        return mjx_step
    return {"euler": euler_step, "rk4": rk4_step}[integrator]
