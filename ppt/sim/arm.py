"""A 7-DoF arm that swings and lets the plane go, in MJX: its model, a swing, the release.

The arm is written here from the Franka Emika Panda's published kinematics and limits (Franka's
robot documentation: the modified (Craig) Denavit-Hartenberg parameters, the joints' position,
velocity and torque limits; the links' masses as identified by Gaz et al., "Dynamic Identification
of the Franka Emika Panda Robot", RA-L 2019). Its links are capsules whose inertia MuJoCo computes
from their geometry (the identified inertias are not used), it has no collisions (a swing in free
space), and a hand at the flange holds the plane at the site ``release``, whose frame is the
plane's launch frame of ``ppt.sim.throw``: its y axis is the plane's nose (the hand's approach
axis), its z axis the plane's up. The plane's few grams are left out of the swing.

Each joint has one servo, a position actuator with velocity feedback (``kp``, ``kv``), limited to
the joint's torque (its ``forcerange``): driven with ``servo_control`` it tracks a profile's angle
and velocity, ``kp (q* - q) + kv (dq* - dq)``. ``swing`` flies a minimum-jerk profile from one
posture to another (``minimum_jerk``) with ``mjx.step`` and returns the hand's state at the
release time; batched over arms with ``vmap`` (the model shared, ``in_axes=None``). ``arm_throws``
swings, releases and flies the planes in one program.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from scipy.optimize import linprog

from ppt.sim.model import Fleet
from ppt.sim.rotation import quat_mul
from ppt.sim.throw import Flight, FlightConfig, Launch, throw

# Franka's modified DH parameters, joint i's (a_{i-1}, d_i, alpha_{i-1}) in metres and radians,
# and the flange's.
DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
)
FLANGE = (0.0, 0.107, 0.0)
LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])  # rad
UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
VELOCITY = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])  # rad/s
TORQUE = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # N m
MASS = (4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522)  # kg, links 1 to 7
HAND_MASS = 0.73  # kg
HAND_REACH = 0.1034  # m, the flange to the fingertips' centre, where the plane is held
KP = np.array([3000.0, 3000.0, 3000.0, 3000.0, 300.0, 300.0, 300.0])  # N m / rad
KV = np.array([60.0, 60.0, 60.0, 60.0, 6.0, 6.0, 6.0])  # N m s / rad
TIMESTEP = 0.002  # s
RELEASE_SITE = 0  # the model's only site
HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])  # a posture well inside the limits


def dh_frame(a: float, d: float, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Joint i's body frame in link i-1's, (pos, quat): RotX(alpha) TransX(a) TransZ(d), the joint
    turning about its own z axis at the origin."""
    pos = np.array([a, -d * np.sin(alpha), d * np.cos(alpha)])
    return pos, np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])


def build_arm_spec() -> mujoco.MjSpec:
    """The arm's MJCF as an ``MjSpec``; ``.compile()`` gives MuJoCo C's model."""
    spec = mujoco.MjSpec()
    spec.modelname = "ppt_arm"
    spec.compiler.degree = False  # the joint ranges are in radians
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT  # free space: no collisions
    frames = [dh_frame(*row) for row in DH]
    parent = spec.worldbody
    for i, ((pos, quat), mass) in enumerate(zip(frames, MASS)):
        body = parent.add_body(name=f"link{i + 1}", pos=list(pos), quat=list(quat))
        body.add_joint(
            name=f"joint{i + 1}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
            range=[LOWER[i], UPPER[i]], armature=0.1,
        )  # fmt: skip
        end = frames[i + 1][0] if i + 1 < len(frames) else np.array([0.0, 0.0, FLANGE[1]])
        radius = 0.06 if i < 4 else 0.045
        shape = dict(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0])
        if np.linalg.norm(end) > 1e-9:
            shape = dict(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[radius, 0, 0], fromto=[0, 0, 0, *end])
        body.add_geom(**shape, mass=mass, contype=0, conaffinity=0, rgba=[0.9, 0.9, 0.9, 1])
        parent = body
    hand = parent.add_body(name="hand", pos=[0, 0, FLANGE[1]], quat=[np.cos(-np.pi / 8), 0, 0, np.sin(-np.pi / 8)])
    hand.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.1, 0.03], pos=[0, 0, 0.03], mass=HAND_MASS,
        contype=0, conaffinity=0, rgba=[0.2, 0.2, 0.2, 1],
    )  # fmt: skip
    # The plane's frame: its nose (y) along the hand's approach axis (z), its up (z) along -y.
    hand.add_site(name="release", pos=[0, 0, HAND_REACH], quat=[np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    for i in range(len(DH)):
        spec.add_actuator(
            name=f"servo{i + 1}", target=f"joint{i + 1}", trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gainprm=[KP[i]] + [0.0] * 9, biasprm=[0.0, -KP[i], -KV[i]] + [0.0] * 7,
            biastype=mujoco.mjtBias.mjBIAS_AFFINE, forcerange=[-TORQUE[i], TORQUE[i]],
            forcelimited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )  # fmt: skip
    return spec


def build_arm() -> tuple[mujoco.MjModel, mjx.Model]:
    """MuJoCo C's model of the arm and the same model for MJX."""
    model = build_arm_spec().compile()
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "release") == RELEASE_SITE
    return model, mjx.put_model(model)


def servo_control(q: jax.Array, dq: jax.Array) -> jax.Array:
    """The servos' controls (7,) that track angle ``q`` and velocity ``dq``: the actuator's force is
    ``kp (ctrl - q) - kv dq``, so a control of ``q* + (kv / kp) dq*`` gives ``kp (q* - q) + kv (dq* - dq)``."""
    return q + jnp.asarray(KV / KP, q.dtype) * dq


def minimum_jerk(start: jax.Array, end: jax.Array, duration: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The minimum-jerk profile from ``start`` to ``end`` (7,) over ``duration`` s: angle and
    velocity at time ``t`` (held at ``end`` after it). Its peak speed is 15/8 |end - start| / duration."""
    u = jnp.clip(t / duration, 0.0, 1.0)
    s = u**3 * (10 - 15 * u + 6 * u**2)
    ds = 30 * u**2 * (1 - u) ** 2 / duration
    return start + (end - start) * s, (end - start) * ds


def shortest_duration(start: np.ndarray, end: np.ndarray) -> float:
    """The shortest minimum-jerk duration from ``start`` to ``end`` within every joint's velocity limit."""
    return float(np.max(15 / 8 * np.abs(np.asarray(end) - np.asarray(start)) / VELOCITY))


@struct.dataclass
class Release:
    """The hand's ``release`` site when the plane leaves it, (..., n) each: position, orientation
    (the plane's launch quaternion), linear and angular velocity in the world frame; and the arm's."""

    position: jax.Array  # (3,)
    quat: jax.Array  # (4,)
    velocity: jax.Array  # (3,)
    angular_velocity: jax.Array  # (3,)
    qpos: jax.Array  # (7,)
    qvel: jax.Array  # (7,)
    peak_torque: jax.Array  # (7,) the largest |servo force| of the swing so far, N m


def release_state(m: mjx.Model, d: mjx.Data, site: int) -> tuple[jax.Array, ...]:
    """(position, quat (w >= 0), velocity, angular velocity) of site ``site``, from the data's
    kinematics: its body's orientation turned by the site's own, and the body's Jacobian at it."""
    body = m.site_bodyid[site]
    position = d.site_xpos[site]
    quat = quat_mul(d.xquat[body], m.site_quat[site])
    jacp, jacr = mjx.jac(m, d, position, body)  # (nv, 3) each
    return position, quat * jnp.where(quat[0] < 0, -1.0, 1.0), d.qvel @ jacp, d.qvel @ jacr


def release_launch(release: Release) -> Launch:
    """The plane's launch as the hand lets it go: the release site's position, orientation,
    velocity and spin (the site's frame is the plane's launch frame), for ``ppt.sim.throw.throw``."""
    return Launch(release.position, release.quat, release.velocity, spin=release.angular_velocity)


@functools.partial(jax.jit, static_argnames=("steps",))
def swing(
    m: mjx.Model, start: jax.Array, end: jax.Array, duration: jax.Array, release_time: jax.Array, steps: int
) -> Release:
    """One arm from rest at ``start`` driven along the minimum-jerk profile to ``end`` over
    ``duration`` s until the physics step at or after ``release_time``, which must come within
    ``steps`` steps (the arm's data stay as they were then for the remaining steps, so that a batch
    of arms releasing at different times is one program); the release site's state then. ``jax.vmap``
    it over arms, ``m`` shared."""
    d = mjx.forward(m, mjx.make_data(m).replace(qpos=start))
    release_step = jnp.ceil(release_time / m.opt.timestep - 1e-6).astype(jnp.int32)

    def step(carry, i):
        d, peak = carry
        q, dq = minimum_jerk(start, end, duration, i * m.opt.timestep)
        moved = mjx.step(m, d.replace(ctrl=servo_control(q, dq)))
        going = i < release_step
        d = jax.tree.map(lambda new, old: jnp.where(going, new, old), moved, d)
        return (d, jnp.where(going, jnp.maximum(peak, jnp.abs(moved.actuator_force)), peak)), None

    (d, peak), _ = jax.lax.scan(step, (d, jnp.zeros_like(start)), jnp.arange(steps))
    d = mjx.forward(m, d)  # the site's kinematics at the released state (a step leaves them one behind)
    return Release(*release_state(m, d, RELEASE_SITE), d.qpos, d.qvel, peak)


def swing_c(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    start: np.ndarray,
    end: np.ndarray,
    duration: float,
    release_time: float,
    on_step: Callable[[mujoco.MjData], None] | None = None,
) -> Release:
    """``swing`` in MuJoCo C for one arm (NumPy in and out): the same profile, servos and release
    step. It is the reference ``swing`` is tested against, and the fast way to swing one arm on a CPU
    (MJX's step is tens of milliseconds there, MuJoCo C's a few microseconds). ``on_step`` sees the
    data after every step (a film records the joints there)."""
    mujoco.mj_resetData(model, data)
    data.qpos[:] = start
    mujoco.mj_forward(model, data)
    times = np.arange(int(np.ceil(release_time / model.opt.timestep - 1e-6)))[:, None] * model.opt.timestep
    q, dq = (np.asarray(x, np.float64) for x in minimum_jerk(jnp.asarray(start), jnp.asarray(end), duration, times))
    peak = np.zeros(model.nu)
    for ctrl in q + KV / KP * dq:  # servo_control, row by row
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
        peak = np.maximum(peak, np.abs(data.actuator_force))
        if on_step is not None:
            on_step(data)
    mujoco.mj_forward(model, data)
    velocity, quat = np.zeros(6), np.zeros(4)
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, RELEASE_SITE, velocity, 0)
    mujoco.mju_mat2Quat(quat, data.site_xmat[RELEASE_SITE])
    return Release(
        data.site_xpos[RELEASE_SITE].copy(), quat * np.where(quat[0] < 0, -1.0, 1.0), velocity[3:], velocity[:3],
        data.qpos.copy(), data.qvel.copy(), peak,
    )  # fmt: skip


@functools.partial(jax.jit, static_argnames=("flight", "steps"))
def arm_throws(
    m: mjx.Model,
    fleet: Fleet,
    start: jax.Array,
    end: jax.Array,
    duration: jax.Array,
    release_time: jax.Array,
    target: jax.Array,
    flight: FlightConfig,
    steps: int,
) -> tuple[Release, Flight]:
    """B arms swing (``swing``, the model shared; ``start``, ``end`` (B, 7), ``duration``,
    ``release_time`` (B,)) and let their planes go, and plane b of ``fleet`` flies from arm b's hand
    (``release_launch``) to target b (B, 3): the whole throw in one program."""
    release = jax.vmap(swing, in_axes=(None, 0, 0, 0, 0, None))(m, start, end, duration, release_time, steps)
    return release, throw(fleet, release_launch(release), target, flight)


class ReleaseBound(NamedTuple):
    """The fastest release along the plane's nose at one posture, within the joints' velocity limits."""

    speed: float  # m/s
    qvel: np.ndarray  # (7,) rad/s, the joint speeds that give it
    pitch: float  # degrees, the nose's elevation
    yaw: float  # degrees, its heading (0 along +y, positive towards -x, as ppt.sim.throw counts it)
    roll: float  # degrees, the wings' tilt from level (0 for every launch ppt.sim.throw.launch_from_action makes)
    spin: float  # rad/s, the hand's angular speed at that release


def plane_attitude(frame: np.ndarray) -> tuple[float, float, float]:
    """(pitch, yaw, roll) in degrees of a plane whose body axes are the columns of ``frame`` (3, 3):
    x the right wing, y the nose, z up (``ppt.sim.throw``'s launch frame)."""
    nose, right = frame[:, 1], frame[:, 0]
    pitch = np.degrees(np.arcsin(np.clip(nose[2], -1.0, 1.0)))
    yaw = np.degrees(np.arctan2(-nose[0], nose[1]))
    level = np.cross(nose, [0.0, 0.0, 1.0])
    level /= max(np.linalg.norm(level), 1e-12)
    roll = np.degrees(np.arctan2(np.dot(right, np.cross(level, nose)), np.dot(right, level)))
    return float(pitch), float(yaw), float(roll)


def release_bound(
    model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray, velocity_limit: np.ndarray = VELOCITY
) -> ReleaseBound:
    """At posture ``qpos``, the largest speed s of the release site along the plane's nose n that
    joint speeds within ``velocity_limit`` give: the linear programme max s, J qvel = s n, |qvel| <=
    limit (J the site's translational Jacobian). It bounds what a swing through that posture can
    release from above: a swing must also reach those joint speeds from rest within the joints'
    ranges and torques. Any slower release along n is reachable too (the programme is homogeneous)."""
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, RELEASE_SITE)
    frame = data.site_xmat[RELEASE_SITE].reshape(3, 3)
    nose = frame[:, 1]
    cost = np.zeros(model.nv + 1)
    cost[-1] = -1.0  # maximise s
    solved = linprog(
        cost, A_eq=np.hstack([jacp, -nose[:, None]]), b_eq=np.zeros(3),
        bounds=[(-v, v) for v in velocity_limit] + [(0.0, None)], method="highs",
    )  # fmt: skip
    if solved.status != 0:
        raise RuntimeError(f"the release programme at {qpos} did not solve: {solved.message}")
    qvel = solved.x[:-1]
    return ReleaseBound(float(solved.x[-1]), qvel, *plane_attitude(frame), float(np.linalg.norm(jacr @ qvel)))
