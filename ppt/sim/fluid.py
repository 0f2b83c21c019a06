"""MuJoCo's fluid models in JAX, for one free-flying body (``mj_passive``'s ``qfrc_fluid``).

MJX's JAX backend has only the inertia-box model, which gives drag and no lift. A paper plane
needs MuJoCo's ellipsoid model: per geom, added mass, viscous (Stokes) resistance, blunt and
slender quadratic drag, angular drag, Kutta-Joukowski lift and Magnus lift (MuJoCo's
documentation, "Fluid forces"). Both are written here term by term after MuJoCo C
(``engine_passive.c``), each force applied at the element's own centre, and checked against
MuJoCo C's ``qfrc_fluid`` in tests/sim/test_fluid.py.

An *element* is a frame that the model computes a local force in: a geom (ellipsoid model) or
the body's principal-inertia frame (inertia-box model). Every function here acts on one world;
``vmap`` batches them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ppt.sim.model import Fleet
from ppt.sim.rotation import quat_to_mat

MINVAL = 1e-15  # MuJoCo's mjMINVAL
PLANE_BODY = 1  # body 0 is the world


def _norm(v: jax.Array) -> jax.Array:
    """||v||_2 with a zero (not NaN) derivative at v = 0: a launch has no spin, and gradients
    through the simulator start there. Same value as ``jnp.linalg.norm``."""
    sq = jnp.sum(v * v)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def _ellipsoid_local_force(
    ang: jax.Array, lin: jax.Array, size: jax.Array, coef: jax.Array, density: jax.Array, viscosity: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Local (torque, force) on one ellipsoid from its local angular and linear velocity (3,) each.

    coef: (12,) one row of MuJoCo's ``geom_fluid``: interaction coefficient, blunt, slender,
    angular drag, Kutta lift, Magnus lift, virtual mass (3), virtual inertia (3).
    """
    interaction, blunt, slender, ang_drag, kutta, magnus = (coef[i] for i in range(6))
    virtual_mass, virtual_inertia = coef[6:9], coef[9:12]

    # Added mass (mj_addedMassForces, without the acceleration terms, as MuJoCo does).
    lin_mom = density * virtual_mass * lin
    ang_mom = density * virtual_inertia * ang
    torque = jnp.cross(lin_mom, lin) + jnp.cross(ang_mom, ang)
    force = jnp.cross(lin_mom, ang)

    # Viscous forces (mj_viscousForces).
    s0, s1, s2 = size[0], size[1], size[2]
    volume = 4.0 / 3.0 * jnp.pi * s0 * s1 * s2
    d_max = jnp.max(size)
    d_min = jnp.min(size)
    d_mid = s0 + s1 + s2 - d_max - d_min
    a_max = jnp.pi * d_max * d_mid

    magnus_force = jnp.cross(ang, lin) * (magnus * density * volume)

    # MuJoCo's projected area and angle of attack, with the semi-axis products (s1 s2, s2 s0, s0 s1)
    # scaled by the largest, c: pair = c p. Its sums of p^4 v^2 and (p v)^2 are homogeneous, so the
    # values are MuJoCo's, but for a thin plate edge-on MuJoCo's sum of pair^4 v^2 is near 1e-20,
    # and the derivative of a quotient by it squares it below float32's range: a NaN tangent,
    # which stopped every forward-mode fit through a flight that ever went edge-on (docs/physics.md).
    pair = jnp.stack([s1 * s2, s2 * s0, s0 * s1])
    c = jnp.max(pair)
    p = pair / c
    proj_denom = jnp.sum(p**4 * lin**2)  # MuJoCo's proj_denom / c^4
    proj_num = jnp.sum((p * lin) ** 2)  # MuJoCo's proj_num / c^2
    a_proj = jnp.pi * c * jnp.sqrt(proj_denom / jnp.maximum(MINVAL / c**2, proj_num))
    speed = _norm(lin)
    # MuJoCo 3.17 divides without the mjMINVAL floor here: for a thin plate moving edge-on,
    # speed * proj_denom is far below 1e-15 and the floor would cut the lift (checked in tests).
    denom = speed * proj_denom
    cos_alpha = jnp.where(denom > 0, proj_num / jnp.where(denom > 0, denom, 1.0), 0.0)  # MuJoCo's times c^2
    kutta_circ = jnp.cross(p**2 * lin, lin) * (kutta * density * cos_alpha * a_proj)  # c^2 and 1/c^2 cancel
    kutta_force = jnp.cross(kutta_circ, lin)

    eq_sphere_d = 2.0 / 3.0 * (s0 + s1 + s2)
    lin_visc_force_coef = 3.0 * jnp.pi * eq_sphere_d
    lin_visc_torq_coef = jnp.pi * eq_sphere_d**3

    i_max = 8.0 / 15.0 * jnp.pi * d_mid * d_max**4
    others = jnp.stack([jnp.maximum(s1, s2), jnp.maximum(s2, s0), jnp.maximum(s0, s1)])
    ii = 8.0 / 15.0 * jnp.pi * size * others**4
    mom_visc = ang * (ang_drag * ii + slender * (i_max - ii))

    drag_lin_coef = viscosity * lin_visc_force_coef + density * speed * (a_proj * blunt + slender * (a_max - a_proj))
    drag_ang_coef = viscosity * lin_visc_torq_coef + density * _norm(mom_visc)

    torque = torque - drag_ang_coef * ang
    force = force + magnus_force + kutta_force - drag_lin_coef * lin
    return interaction * torque, interaction * force


def _inertia_box_local_force(
    ang: jax.Array, lin: jax.Array, inertia: jax.Array, mass: jax.Array, density: jax.Array, viscosity: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Local (torque, force) of MuJoCo's inertia-box model: drag of the equivalent box, no lift."""
    i0, i1, i2 = inertia[0], inertia[1], inertia[2]
    sums = jnp.stack([i1 + i2 - i0, i0 + i2 - i1, i0 + i1 - i2])
    box = jnp.sqrt(jnp.maximum(MINVAL, sums) / mass * 6.0)
    diam = jnp.mean(box)
    torque = -jnp.pi * diam**3 * viscosity * ang
    force = -3.0 * jnp.pi * diam * viscosity * lin
    b0, b1, b2 = box[0], box[1], box[2]
    face = jnp.stack([b1 * b2, b0 * b2, b0 * b1])
    ang_scale = jnp.stack([b0 * (b1**4 + b2**4), b1 * (b0**4 + b2**4), b2 * (b0**4 + b1**4)])
    force = force - 0.5 * density * face * jnp.abs(lin) * lin
    torque = torque - density * ang_scale * jnp.abs(ang) * ang / 64.0
    return torque, force


def fluid_qfrc(world: Fleet, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """Generalized fluid force (6,) on the plane's free joint at state qpos (7,), qvel (6,).

    The plane's frame is at its COM (``ppt.sim.model``), so a point's velocity is v + w x (p - x).
    Free-joint convention: qvel[:3] world linear velocity, qvel[3:] body-frame angular velocity;
    the rotational part of the result is a body-frame torque, as in MuJoCo.
    """
    m = world.model
    x = qpos[:3]
    rot = quat_to_mat(qpos[3:7])
    omega = rot @ qvel[3:6]  # world angular velocity

    if world.fluid_model == "ellipsoid":
        geoms = jnp.asarray(world.fluid_geoms)
        frames = rot @ jax.vmap(quat_to_mat)(m.geom_quat[geoms])  # (G, 3, 3) geom_xmat
        points = x + m.geom_pos[geoms] @ rot.T  # (G, 3) geom_xpos
        local = jax.tree_util.Partial(_ellipsoid_local_force, density=m.opt.density, viscosity=m.opt.viscosity)
        params = (m.geom_size[geoms], world.geom_fluid[geoms])
    else:
        frames = (rot @ quat_to_mat(m.body_iquat[PLANE_BODY]))[None]  # ximat
        points = x[None]  # xipos: the frame is at the COM
        local = jax.tree_util.Partial(_inertia_box_local_force, density=m.opt.density, viscosity=m.opt.viscosity)
        params = (m.body_inertia[PLANE_BODY][None], m.body_mass[PLANE_BODY][None])

    arm = points - x
    point_vel = qvel[:3] + jnp.cross(omega, arm) - m.opt.wind
    local_ang = jnp.einsum("gji,j->gi", frames, omega)
    local_lin = jnp.einsum("gji,gj->gi", frames, point_vel)
    torque, force = jax.vmap(local)(local_ang, local_lin, *params)
    torque = jnp.einsum("gij,gj->gi", frames, torque)
    force = jnp.einsum("gij,gj->gi", frames, force)
    total_torque = jnp.sum(torque + jnp.cross(arm, force), axis=0)  # about the COM, world frame
    return jnp.concatenate([jnp.sum(force, axis=0), rot.T @ total_torque])
