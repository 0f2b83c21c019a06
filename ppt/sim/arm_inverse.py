"""From a launch to the arm's motion: the swing that releases the plane at a given pitch, yaw and speed.

A launch of ``ppt.sim.throw.launch_from_action`` is the plane's nose at (pitch, yaw), its wings
level, moving along its nose at ``speed``. The arm gives it at the release as the site's frame and
velocity, so a launch asks six numbers of the arm's state (q, dq) at the release: the nose's
direction (2), the roll (1), the velocity (3). The map goes in two steps, batched over launches:

1. **The release state** (``solve_release``): the posture q and joint speeds dq whose release site
   holds the asked attitude and velocity, by Levenberg-Marquardt through the arm's forward
   kinematics in JAX (``site_pose``: the chain MuJoCo compiled, equal to its kinematics; the site's
   velocity J(q) dq as the derivative of its position along dq), from several starting postures, with q kept inside ``RANGE_SHARE`` of each joint's
   range and |dq| within ``SPEED_SHARE`` of its velocity limit by a smooth squashing, and each joint
   left the room for a swing of ``MAX_DURATION`` through it (``swing_room``). Nine launch residuals
   in fourteen unknowns: a weak pull of the unknowns towards the ranges' middles and rest makes the
   system well posed.
2. **The swing** (``release_swing``, ``realise``): a minimum-jerk profile released at its middle,
   where its speed peaks, passes through (q, dq) exactly; its duration is ``MAX_DURATION`` where the
   room is there, else the longest whose start and end stay within the ranges. The servos lag the profile a little,
   so the swing is flown (in MJX, ``mjx_swings``, or MuJoCo C, ``c_swings``) and the commanded release
   state corrected by what it missed, ``rounds`` times: the command moves by (asked state - achieved state).

``launch_errors`` compares the achieved release with the asked launch: speed, pitch, yaw, roll and
the angle between the velocity and the nose. A launch is *reachable* where step 1 meets the asked
launch within the limits; the arm cannot give the rest (it is too slow for most of the task's
speeds: ``docs/arm.md``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from ppt.sim import arm
from ppt.sim.rotation import quat_to_mat

RANGE_SHARE = 0.9  # the release posture within this share of each joint's range about its middle
SPEED_SHARE = 0.95  # the release's joint speeds within this share of their limits (room for the correction)
MAX_DURATION = 1.2  # s, the swing's length (shorter ones saturate the shoulder's torque; longer need more room)
ANGLE_SCALE = np.deg2rad(1.0)  # the residuals' units: one degree ...
SPEED_SCALE = 0.1  # ... and 0.1 m/s
PULL = 1e-2  # the unknowns' pull towards the ranges' middles and rest, in those units
ROOM_SCALE = 0.01  # rad: a joint's want of room for the full swing, in the residuals' units (``swing_room``)
STARTS = 32  # starting postures of the release solve ...
ITERATIONS = 150  # ... and its Levenberg-Marquardt steps from each (docs/arm.md's numbers)
REACHABLE = 0.5  # a launch is reachable where the release state meets it within this, in those units


@struct.dataclass
class ReleaseState:
    """The arm's state at the release for each launch (..., 7) each, and how well its kinematics meet the
    asked launch: ``miss`` (...,) the residuals' largest, in units of 1 degree and 0.1 m/s."""

    qpos: jax.Array
    qvel: jax.Array
    miss: jax.Array


@struct.dataclass
class ArmMotion:
    """The swings that realise the asked launches (``ppt.sim.arm.swing``'s arguments, (..., 7) and (...,)),
    the release state they aim at, and the release they achieved in MJX."""

    start: jax.Array
    end: jax.Array
    duration: jax.Array
    release_time: jax.Array
    aim: ReleaseState
    release: arm.Release


def nose_of(pitch: jax.Array, yaw: jax.Array) -> jax.Array:
    """The unit nose of a launch at ``pitch`` and ``yaw`` (radians), as ``launch_from_action`` points it."""
    return jnp.stack([-jnp.sin(yaw) * jnp.cos(pitch), jnp.cos(yaw) * jnp.cos(pitch), jnp.sin(pitch)], axis=-1)


def attitude(frame: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(pitch, yaw, roll) in radians of a plane whose body axes are the columns of ``frame`` (3, 3):
    x the right wing, y the nose, z up. ``ppt.sim.arm.plane_attitude`` in JAX."""
    nose, right = frame[:, 1], frame[:, 0]
    pitch = jnp.arcsin(jnp.clip(nose[2], -1.0, 1.0))
    yaw = jnp.arctan2(-nose[0], nose[1])
    level = jnp.cross(nose, jnp.array([0.0, 0.0, 1.0], nose.dtype))
    level = level / jnp.maximum(jnp.linalg.norm(level), 1e-12)
    roll = jnp.arctan2(jnp.dot(right, jnp.cross(level, nose)), jnp.dot(right, level))
    return pitch, yaw, roll


@struct.dataclass
class Chain:
    """The arm's kinematic chain as MuJoCo compiled it, for a JAX forward kinematics that compiles in
    seconds (MJX's ``kinematics`` under two nested forward derivatives and ``vmap`` took minutes on
    two CPU cores): each link's position (7, 3) and orientation (7, 3, 3) in its parent's frame, its
    joint turning about its own z; then the hand's (3,), (3, 3) and the release site's in the hand."""

    link_pos: jax.Array
    link_rot: jax.Array
    hand_pos: jax.Array
    hand_rot: jax.Array
    site_pos: jax.Array
    site_rot: jax.Array


def chain_of(model: mujoco.MjModel) -> Chain:
    """The chain of ``ppt.sim.arm.build_arm``'s model: bodies 1..7 the links, body 8 the hand."""
    assert np.all(model.jnt_bodyid == np.arange(1, 8)) and np.all(model.jnt_axis == [0.0, 0.0, 1.0])
    assert np.all(model.jnt_pos == 0.0) and model.site_bodyid[arm.RELEASE_SITE] == 8

    def rot(quat):
        out = np.zeros(9)
        mujoco.mju_quat2Mat(out, quat)
        return out.reshape(3, 3)

    rots = np.stack([rot(q) for q in model.body_quat])
    return Chain(
        jnp.asarray(model.body_pos[1:8]), jnp.asarray(rots[1:8]), jnp.asarray(model.body_pos[8]),
        jnp.asarray(rots[8]), jnp.asarray(model.site_pos[arm.RELEASE_SITE]),
        jnp.asarray(rot(model.site_quat[arm.RELEASE_SITE])),
    )  # fmt: skip


def _turn_z(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(angle), jnp.ones_like(angle)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])])


def site_pose(chain: Chain, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The release site's position (3,) and frame (3, 3) at joint angles ``qpos`` (7,), as MuJoCo's kinematics."""
    pos, rot = jnp.zeros(3, qpos.dtype), jnp.eye(3, dtype=qpos.dtype)
    for i in range(7):
        pos = pos + rot @ chain.link_pos[i].astype(qpos.dtype)
        rot = rot @ chain.link_rot[i].astype(qpos.dtype) @ _turn_z(qpos[i])
    pos, rot = pos + rot @ chain.hand_pos.astype(qpos.dtype), rot @ chain.hand_rot.astype(qpos.dtype)
    return pos + rot @ chain.site_pos.astype(qpos.dtype), rot @ chain.site_rot.astype(qpos.dtype)


def site_kinematics(chain: Chain, qpos: jax.Array, qvel: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The release site's frame (3, 3) and linear velocity (3,) at joint angles ``qpos`` and speeds
    ``qvel`` (7,): the velocity is the derivative of the site's position along ``qvel``."""
    (_, frame), (velocity, _) = jax.jvp(functools.partial(site_pose, chain), (qpos,), (qvel,))
    return frame, velocity


def _squash(x: jax.Array, dtype) -> tuple[jax.Array, jax.Array]:
    """The unknowns x (14,) to (qpos, qvel) inside the shares of the ranges and speed limits."""
    middle = jnp.asarray((arm.LOWER + arm.UPPER) / 2, dtype)
    half = jnp.asarray(RANGE_SHARE * (arm.UPPER - arm.LOWER) / 2, dtype)
    return middle + half * jnp.tanh(x[:7]), jnp.asarray(SPEED_SHARE * arm.VELOCITY, dtype) * jnp.tanh(x[7:])


def _unsquash(qpos: jax.Array) -> jax.Array:
    """The posture's unknowns (7,), clipped inside the share of the range."""
    middle, half = (arm.LOWER + arm.UPPER) / 2, RANGE_SHARE * (arm.UPPER - arm.LOWER) / 2
    return jnp.arctanh(jnp.clip((qpos - middle) / half, -0.99, 0.99))


def release_residuals(chain: Chain, qpos: jax.Array, qvel: jax.Array, launch: jax.Array) -> jax.Array:
    """How far the release state (qpos, qvel) is from launch (pitch deg, yaw deg, speed m/s), (9,) in
    units of 1 degree and 0.1 m/s: the nose (3) and the right wing (3, level: an upright plane, no
    roll), and the velocity along the nose (3)."""
    frame, velocity = site_kinematics(chain, qpos, qvel)
    pitch, yaw = jnp.deg2rad(launch[0]), jnp.deg2rad(launch[1])
    nose = nose_of(pitch, yaw)
    right = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)])  # level, the plane upright
    return jnp.concatenate(
        [
            (frame[:, 1] - nose) / ANGLE_SCALE,
            (frame[:, 0] - right) / ANGLE_SCALE,
            (velocity - launch[2] * nose) / SPEED_SCALE,
        ]
    )


def swing_room(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """How far each joint (7,) lacks the room for a swing of ``MAX_DURATION`` through (qpos, qvel), in
    units of ``ROOM_SCALE`` (0 where it has it): a minimum-jerk swing at speed dq at its middle
    turns (4/15) dq T each side, so a shorter swing must fit, whose steeper acceleration needs more
    torque than the servos have."""
    lower, upper = jnp.asarray(arm.LOWER, qpos.dtype), jnp.asarray(arm.UPPER, qpos.dtype)
    need = 4 / 15 * MAX_DURATION * jnp.abs(qvel)
    return jnp.maximum(need - jnp.minimum(qpos - lower, upper - qpos), 0.0) / ROOM_SCALE


def _solve_one(chain: Chain, launch: jax.Array, x0: jax.Array, iterations: int) -> tuple[jax.Array, jax.Array]:
    """Levenberg-Marquardt from x0 (14,) for one launch (3,): the unknowns and their cost."""

    def residuals(x):
        q, dq = _squash(x, launch.dtype)
        return jnp.concatenate([release_residuals(chain, q, dq, launch), swing_room(q, dq), PULL * x])

    def cost(x):
        return jnp.sum(residuals(x) ** 2)

    def step(carry, _):
        x, c, damping = carry
        r, jac = residuals(x), jax.jacfwd(residuals)(x)
        normal = jac.T @ jac
        move = jnp.linalg.solve(normal + damping * jnp.diag(jnp.diag(normal) + 1e-6), -jac.T @ r)
        trial = x + move
        c_trial = cost(trial)
        better = c_trial < c
        return (jnp.where(better, trial, x), jnp.where(better, c_trial, c), damping * jnp.where(better, 0.3, 4.0)), None

    (x, c, _), _ = jax.lax.scan(step, (x0, cost(x0), jnp.asarray(1e-2, launch.dtype)), None, length=iterations)
    return x, c


def starting_postures(starts: int = STARTS, seed: int = 0) -> np.ndarray:
    """(starts, 7): the home posture, then postures drawn within the ranges' shares."""
    rng = np.random.default_rng(seed)
    middle, half = (arm.LOWER + arm.UPPER) / 2, RANGE_SHARE * (arm.UPPER - arm.LOWER) / 2
    return np.concatenate([arm.HOME[None], middle + half * rng.uniform(-0.8, 0.8, (starts - 1, 7))])


@functools.partial(jax.jit, static_argnames=("iterations",))
def solve_release(chain: Chain, launch: jax.Array, postures: jax.Array, iterations: int = ITERATIONS) -> ReleaseState:
    """The release state for each launch (B, 3) (pitch deg, yaw deg, speed m/s), from every starting
    posture (S, 7) turned about joint 1 towards the asked yaw, the best start kept. Batched with
    ``vmap`` over launches and starts; the model shared."""

    def one(launch):
        def from_posture(q):
            frame, _ = site_kinematics(chain, q, jnp.zeros_like(q))
            _, yaw, _ = attitude(frame)
            turn = jnp.deg2rad(launch[1]) - yaw
            q = q.at[0].add(jnp.arctan2(jnp.sin(turn), jnp.cos(turn)))
            x0 = jnp.concatenate([_unsquash(q), jnp.zeros(7, q.dtype)])
            return _solve_one(chain, launch, x0, iterations)

        xs, costs = jax.vmap(from_posture)(postures)
        x = xs[jnp.argmin(costs)]
        q, dq = _squash(x, launch.dtype)
        return ReleaseState(q, dq, jnp.max(jnp.abs(release_residuals(chain, q, dq, launch))))

    return jax.vmap(one)(launch)


def release_swing(qpos: jax.Array, qvel: jax.Array) -> tuple[jax.Array, ...]:
    """The minimum-jerk swing (start, end (..., 7), duration, release_time (...,)) released at its middle
    that passes through (qpos, qvel): the change is (8/15) qvel duration, the duration the longest up to
    ``MAX_DURATION`` that keeps start and end within the ranges, in whole pairs of physics steps."""
    margin = jnp.minimum(qpos - jnp.asarray(arm.LOWER, qpos.dtype), jnp.asarray(arm.UPPER, qpos.dtype) - qpos)
    longest = jnp.min(15 / 4 * jnp.maximum(margin, 0.0) / jnp.maximum(jnp.abs(qvel), 1e-9), axis=-1)
    pair = 2 * arm.TIMESTEP
    duration = jnp.maximum(jnp.floor(jnp.minimum(longest, MAX_DURATION) / pair), 1.0) * pair
    change = 8 / 15 * qvel * duration[..., None]
    return qpos - change / 2, qpos + change / 2, duration, duration / 2


Swings = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], arm.Release]
"""B swings (start, end (B, 7), duration, release_time (B,)) to their releases (B, ...)."""

_swings = jax.jit(jax.vmap(arm.swing, in_axes=(None, 0, 0, 0, 0, None)), static_argnums=5)


def mjx_swings(m: mjx.Model) -> Swings:
    """Swings flown in MJX, every arm in one program: the way on a GPU (on a CPU a step is tens of ms)."""

    def fly(start, end, duration, release_time):
        steps = int(np.ceil(float(np.max(release_time)) / arm.TIMESTEP)) + 1
        return _swings(m, start, end, duration, release_time, steps)

    return fly


def c_swings(model: mujoco.MjModel) -> Swings:
    """Swings flown in MuJoCo C one arm at a time (``arm.swing_c``, equal to MJX's within float32 rounding:
    ``tests/sim/test_arm.py``): the way on a CPU."""
    data = mujoco.MjData(model)

    def fly(start, end, duration, release_time):
        arrays = [np.asarray(x, np.float64) for x in (start, end, duration, release_time)]
        out = [arm.swing_c(model, data, *(x[b] for x in arrays)) for b in range(len(arrays[0]))]
        return jax.tree.map(lambda *x: jnp.asarray(np.stack(x), start.dtype), *out)

    return fly


def realise(swings: Swings, aim: ReleaseState, rounds: int = 3) -> ArmMotion:
    """The swings that release at the aimed states, corrected ``rounds`` times by what the flown swing
    missed (the servos lag the profile): each round flies every swing and moves its commanded
    release state by (aim - achieved), the speeds kept within their limits. The duration is fixed by
    the aim. Returns the last round's swings and their releases."""
    _, _, duration, release_time = release_swing(aim.qpos, aim.qvel)
    limit = jnp.asarray(arm.VELOCITY, aim.qvel.dtype)
    q_cmd, dq_cmd = aim.qpos, aim.qvel
    for r in range(rounds + 1):
        change = 8 / 15 * dq_cmd * duration[..., None]
        start, end = q_cmd - change / 2, q_cmd + change / 2
        release = swings(start, end, duration, release_time)
        if r < rounds:
            q_cmd = q_cmd + aim.qpos - release.qpos
            dq_cmd = jnp.clip(dq_cmd + aim.qvel - release.qvel, -limit, limit)
    return ArmMotion(start, end, duration, release_time, aim, release)


@struct.dataclass
class LaunchErrors:
    """Achieved against asked, (...,) each: |speed| (m/s), pitch, yaw, roll (degrees), and the angle
    between the velocity and the nose (degrees; launches move along the nose)."""

    speed: jax.Array
    pitch: jax.Array
    yaw: jax.Array
    roll: jax.Array
    slip: jax.Array

    def within(self, speed: float = 0.1, angle: float = 1.0) -> jax.Array:
        """Whether every error is inside the tolerances (m/s, degrees)."""
        angles = jnp.stack([self.pitch, self.yaw, self.roll, self.slip])
        return (self.speed <= speed) & jnp.all(angles <= angle, axis=0)


def launch_errors(release: arm.Release, launch: jax.Array) -> LaunchErrors:
    """The achieved release's errors against the asked launches (..., 3) (pitch deg, yaw deg, speed m/s)."""
    shape = launch.shape[:-1]
    frame = jax.vmap(quat_to_mat)(release.quat.reshape(-1, 4))
    pitch, yaw, roll = jax.vmap(attitude)(frame)
    frame = frame.reshape(*shape, 3, 3)
    pitch, yaw, roll = (jnp.rad2deg(a).reshape(shape) for a in (pitch, yaw, roll))
    speed = jnp.linalg.norm(release.velocity, axis=-1)
    nose = frame[..., :, 1]
    slip = jnp.rad2deg(jnp.arccos(jnp.clip(jnp.sum(nose * release.velocity, -1) / jnp.maximum(speed, 1e-9), -1, 1)))
    yaw_error = (yaw - launch[..., 1] + 180.0) % 360.0 - 180.0
    return LaunchErrors(
        jnp.abs(speed - launch[..., 2]), jnp.abs(pitch - launch[..., 0]), jnp.abs(yaw_error), jnp.abs(roll), slip
    )
