"""Quaternion helpers with MuJoCo's conventions: (w, x, y, z), active rotations, unit norm."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def normalize(q: jax.Array) -> jax.Array:
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """(4,) quaternion -> (3, 3) rotation matrix (normalizes first, as mj_kinematics does)."""
    w, x, y, z = normalize(q)
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def axis_angle(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Quaternion of a rotation by ``angle`` (radians) about the unit vector ``axis``."""
    half = 0.5 * angle
    return jnp.concatenate([jnp.cos(half)[..., None], axis * jnp.sin(half)[..., None]], axis=-1)


def heading(vector: jax.Array) -> jax.Array:
    """(...,) the horizontal heading of vectors (..., 3), radians, in the launch yaw's sense: 0
    along +y, positive towards -x; 0 for a vertical or zero vector."""
    return jnp.arctan2(-vector[..., 0], vector[..., 1])


def yaw_turn(vector: jax.Array, angle: jax.Array) -> jax.Array:
    """Vectors (..., 3) turned about the vertical by ``angle`` (...) radians in the launch yaw's
    sense: ``heading`` grows by ``angle``."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    x, y = vector[..., 0], vector[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y, vector[..., 2]], axis=-1)


def quat_integrate(q: jax.Array, omega: jax.Array, dt: jax.Array) -> jax.Array:
    """Rotate q by a body-frame angular velocity omega (3,) for dt (mju_quatIntegrate).

    The zero-rotation branch is written so that gradients stay finite at omega = 0.
    """
    sq = jnp.sum(omega * omega)
    safe = sq > 1e-30
    norm = jnp.sqrt(jnp.where(safe, sq, 1.0))
    axis = jnp.where(safe, omega / norm, jnp.array([1.0, 0.0, 0.0], omega.dtype))
    dq = axis_angle(axis, jnp.where(safe, norm * dt, 0.0))
    return quat_mul(normalize(q), dq)


def bank_angle(q: jax.Array) -> jax.Array:
    """Roll about the nose (body +y), radians, of quaternions q (..., 4): the roll of a yaw, pitch,
    roll decomposition, so it reads as bank at any heading and pitch below 90 degrees; positive
    lowers the right wing (+x)."""
    w, x, y, z = (normalize(q)[..., i] for i in range(4))
    return jnp.arctan2(-2 * (x * z - w * y), 1 - 2 * (x * x + y * y))


def mat_vec(m: jax.Array, v: jax.Array) -> jax.Array:
    """m (..., 3, 3) times v (..., 3), written elementwise.

    XLA lowers tiny batched dots to library calls (one kernel each on a GPU); a multiply and a
    sum fuse with their neighbours. (Measured: worth it for loop constants, not inside the fluid
    model, where XLA's CPU dots were twice as fast.)
    """
    return jnp.sum(m * v[..., None, :], axis=-1)


def mat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """a (..., 3, 3) times b (..., 3, 3), elementwise (see mat_vec)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)
