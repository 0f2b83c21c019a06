"""Throwing a batch of planes: launch states from actions, a flight to the ground, what it recorded.

Action convention (the paper's): ``(pitch, yaw, speed)``. The plane starts level, nose along +y; it
is rotated by ``pitch`` degrees about the x axis (positive: nose up), then by ``yaw`` degrees
about the world z axis (positive: towards -x, i.e. to the left, counter-clockwise seen from
above); it leaves at ``speed`` m/s along its nose, without spin. Actions outside ``ActionBounds``
are clipped.

A flight runs physics steps until the lowest corner of the paper reaches z = 0 or ``max_time``
is reached (then ``landed`` is False). Every physics step updates the minimal distance between the plane's COM and the target;
every ``record_every`` steps a trajectory point of 10 numbers (position, velocity, quaternion) is
kept, so trajectories have a fixed length with a validity mask. A non-finite state stops that
plane: it is flagged ``diverged``, its later points are masked, and its distance and landing are
NaN, so no broken throw passes for a valid one.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ppt.sim.dynamics import step_fn
from ppt.sim.model import Fleet
from ppt.sim.rotation import axis_angle, bank_angle, heading, quat_mul, quat_to_mat, yaw_turn

TRAJECTORY_FEATURES = 10  # position (3), velocity (3), orientation quaternion (4)


@dataclasses.dataclass(frozen=True)
class ActionBounds:
    """Launch bounds: pitch and yaw in degrees, speed in m/s. They cover every target of the task:
    yaw +-45 spans the targets' +-30 degrees with room for planes that turn."""

    pitch: tuple[float, float] = (-20.0, 45.0)
    yaw: tuple[float, float] = (-45.0, 45.0)
    speed: tuple[float, float] = (3.0, 12.0)

    def __post_init__(self):
        for name, (lo, hi) in (("pitch", self.pitch), ("yaw", self.yaw), ("speed", self.speed)):
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"{name} bounds must be finite with low < high, got ({lo}, {hi})")
        if not (self.pitch[0] >= -90 and self.pitch[1] <= 90):
            raise ValueError(f"pitch bounds must lie in [-90, 90] degrees, got {self.pitch}")
        if not (self.yaw[0] >= -180 and self.yaw[1] <= 180):
            raise ValueError(f"yaw bounds must lie in [-180, 180] degrees, got {self.yaw}")
        if not (self.speed[0] >= 0 and self.speed[1] <= 30):
            raise ValueError(f"speed bounds must lie in [0, 30] m/s, got {self.speed}")

    @property
    def low(self) -> np.ndarray:
        return np.array([self.pitch[0], self.yaw[0], self.speed[0]])

    @property
    def high(self) -> np.ndarray:
        return np.array([self.pitch[1], self.yaw[1], self.speed[1]])


@dataclasses.dataclass(frozen=True)
class FlightConfig:
    """How long a flight may last and how it is recorded."""

    max_time: float = 6.0  # s
    record_points: int = 64  # trajectory length

    def __post_init__(self):
        if not (0 < self.max_time <= 60):
            raise ValueError(f"max_time must be in (0, 60] s, got {self.max_time}")
        if not (2 <= self.record_points <= 4096):
            raise ValueError(f"record_points must be in [2, 4096], got {self.record_points}")

    def record_every(self, timestep: float) -> int:
        """Physics steps between two recorded points, so that the record spans max_time."""
        return max(1, math.ceil(self.max_time / timestep / (self.record_points - 1)))


@struct.dataclass
class Launch:
    """Launch states, (B, ...) each: COM position, orientation quaternion, COM velocity, and the
    spin (angular velocity in the world frame, rad/s) where the plane leaves a hand that turns
    (``ppt.sim.arm.release_launch``); None: no spin, as every launch of the task."""

    position: jax.Array  # (B, 3)
    quat: jax.Array  # (B, 4)
    velocity: jax.Array  # (B, 3)
    spin: jax.Array | None = None  # (B, 3)


@struct.dataclass
class Flight:
    """What a batch of throws returns; (B, ...) each.

    trajectory: (B, T, 10) position, velocity, quaternion every ``record_every`` steps, from the
      launch on; points after landing (or divergence) repeat the last state and are masked.
    mask: (B, T) True where a point was recorded in flight (the landing point included).
    min_distance: (B,) minimal COM-target distance over every physics step, metres; NaN if diverged.
    landing_position, landing_time: where and when the lowest corner reached the ground
      (interpolated between physics steps); if it never did, the state at max_time (rounded to a
      physics step) and that time, the trajectory's last points repeating it; NaN if diverged.
    landed, diverged: (B,) bool.
    """

    trajectory: jax.Array
    mask: jax.Array
    min_distance: jax.Array
    landing_position: jax.Array
    landing_time: jax.Array
    landed: jax.Array
    diverged: jax.Array


def launch_from_action(action: jax.Array, position: jax.Array, bounds: ActionBounds = ActionBounds()) -> Launch:
    """Launch states from actions (B, 3) in physical units (see the module doc); clips to bounds."""
    action = jnp.clip(action, jnp.asarray(bounds.low, action.dtype), jnp.asarray(bounds.high, action.dtype))
    pitch, yaw, speed = (jnp.deg2rad(action[..., 0]), jnp.deg2rad(action[..., 1]), action[..., 2])
    x_axis = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], action.dtype), action.shape)
    z_axis = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], action.dtype), action.shape)
    quat = quat_mul(axis_angle(z_axis, yaw), axis_angle(x_axis, pitch))
    nose = jnp.stack([-jnp.sin(yaw) * jnp.cos(pitch), jnp.cos(yaw) * jnp.cos(pitch), jnp.sin(pitch)], axis=-1)
    return Launch(position=jnp.broadcast_to(position, action.shape), quat=quat, velocity=speed[..., None] * nose)


def lowest_height(world: Fleet, qpos: jax.Array) -> jax.Array:
    """Height of the lowest corner of the paper above the ground."""
    rot = quat_to_mat(qpos[3:7])
    return qpos[2] + jnp.min(jnp.sum(world.surface_vertices * rot[2], axis=-1))


@struct.dataclass
class _Carry:
    qpos: jax.Array
    qvel: jax.Array
    low: jax.Array
    time: jax.Array
    min_distance: jax.Array
    landing_position: jax.Array
    landing_time: jax.Array
    landed: jax.Array
    diverged: jax.Array


def _fly_one(
    world: Fleet, launch: Launch, target: jax.Array, stop: jax.Array, config: FlightConfig, engine: str, unroll: int
) -> Flight:
    """One plane's flight (vmapped by :func:`throw`)."""
    step = step_fn(engine, world.integrator)
    dt = world.timestep
    every = config.record_every(dt)
    qpos = jnp.concatenate([launch.position, launch.quat])
    spin = jnp.zeros(3, launch.velocity.dtype) if launch.spin is None else quat_to_mat(launch.quat).T @ launch.spin
    qvel = jnp.concatenate([launch.velocity, spin])  # a free joint's angular velocity is in its body's frame

    def physics_step(_, c: _Carry) -> _Carry:
        new_qpos, new_qvel = step(world, (c.qpos, c.qvel))
        flying = ~(c.landed | c.diverged) & (c.time + 0.5 * dt < config.max_time)
        finite = jnp.all(jnp.isfinite(new_qpos)) & jnp.all(jnp.isfinite(new_qvel))
        ok = flying & finite
        low = lowest_height(world, new_qpos)
        touched = ok & (low <= 0)
        frac = jnp.clip(c.low / jnp.maximum(c.low - low, 1e-12), 0.0, 1.0)
        distance = jnp.linalg.norm(new_qpos[:3] - target)
        keep = lambda new, old: jnp.where(ok, new, old)  # noqa: E731
        return _Carry(
            qpos=keep(new_qpos, c.qpos),
            qvel=keep(new_qvel, c.qvel),
            low=keep(low, c.low),
            time=keep(c.time + dt, c.time),
            min_distance=keep(jnp.minimum(c.min_distance, distance), c.min_distance),
            landing_position=jnp.where(touched, c.qpos[:3] + frac * (new_qpos[:3] - c.qpos[:3]), c.landing_position),
            landing_time=jnp.where(touched, c.time + frac * dt, c.landing_time),
            landed=c.landed | touched,
            diverged=c.diverged | (flying & ~finite),
        )

    def flying(state) -> jax.Array:
        index, c, _ = state
        return (index < jnp.minimum(stop, config.record_points) - 1) & ~(c.landed | c.diverged)

    def record(state):
        index, c, points = state
        points = points.at[index].set(jnp.concatenate([c.qpos[:3], c.qvel[:3], c.qpos[3:7]]))
        c = jax.lax.fori_loop(0, every, physics_step, c, unroll=min(unroll, every))
        return index + 1, c, points

    zero = jnp.zeros((), qpos.dtype)
    carry = _Carry(
        qpos=qpos, qvel=qvel, low=lowest_height(world, qpos), time=zero,
        min_distance=jnp.linalg.norm(qpos[:3] - target), landing_position=qpos[:3], landing_time=zero,
        landed=jnp.array(False), diverged=~(jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))),
    )  # fmt: skip
    # A while loop: under vmap a batch stops as soon as its last plane is down, not at max_time.
    empty = jnp.zeros((config.record_points, TRAJECTORY_FEATURES), qpos.dtype)
    recorded, carry, points = jax.lax.while_loop(flying, record, (jnp.zeros((), jnp.int32), carry, empty))
    last = jnp.concatenate([carry.qpos[:3], carry.qvel[:3], carry.qpos[3:7]])
    in_flight = jnp.arange(config.record_points) < recorded
    trajectory = jnp.where(in_flight[:, None], points, last)
    # In-flight points form a prefix; the state after them (the touchdown, or the last state when
    # time ran out) is valid too, unless the flight diverged.
    mask = jnp.arange(config.record_points) < recorded + ~carry.diverged
    nan = jnp.full((), jnp.nan, qpos.dtype)
    landing_position = jnp.where(carry.landed, carry.landing_position, carry.qpos[:3])
    landing_time = jnp.where(carry.landed, carry.landing_time, carry.time)
    return Flight(
        trajectory=trajectory,
        mask=mask,
        min_distance=jnp.where(carry.diverged, nan, carry.min_distance),
        landing_position=jnp.where(carry.diverged, nan, landing_position),
        landing_time=jnp.where(carry.diverged, nan, landing_time),
        landed=carry.landed,
        diverged=carry.diverged,
    )


def throw(
    fleet: Fleet,
    launch: Launch,
    target: jax.Array,
    config: FlightConfig = FlightConfig(),
    engine: str = "freebody",
    unroll: int = 1,
    stop: jax.Array | int | None = None,
) -> Flight:
    """Fly world b with design b of ``fleet``, launch b and target (B, 3) b. Pure and jittable.

    The fleet must hold exactly B designs (``fleet.take(design_index)`` picks them). ``engine``
    (``ppt.sim.dynamics``): ``mjx`` only to check ppt's step against MJX's; ``unroll``: physics
    steps unrolled per loop iteration, the same throw faster or slower to compile (benchmarks).
    ``stop`` (traced, any value up to ``record_points``): record only the first ``stop`` points and
    stop there, the rest repeating the last and masked: the early part of a path costs only its
    own length, and one program flies every length (``ppt.identify``'s continuation).
    """
    if fleet.num_designs != launch.position.shape[0]:
        raise ValueError(
            f"fleet has {fleet.num_designs} designs for {launch.position.shape[0]} launches: use fleet.take"
        )
    if unroll < 1:
        raise ValueError(f"unroll must be >= 1, got {unroll}")
    step_fn(engine, fleet.integrator)  # validates the engine, before tracing
    one = functools.partial(_fly_one, config=config, engine=engine, unroll=unroll)
    fly = jax.vmap(one, in_axes=(fleet.in_axes(), 0, 0, None))
    stop = config.record_points if stop is None else stop
    return fly(fleet, launch, jnp.broadcast_to(target, launch.position.shape), jnp.asarray(stop, jnp.int32))


def upright(flight: Flight, max_bank_deg: float = 60.0) -> jax.Array:
    """(B,) True where the wings stayed within ``max_bank_deg`` of level (roll about the nose) at
    every valid recorded point: a flight that did not roll over. A diverged flight is not upright."""
    bank = jnp.abs(jnp.rad2deg(bank_angle(flight.trajectory[..., 6:10])))
    return jnp.all((bank < max_bank_deg) | ~flight.mask, axis=-1) & ~flight.diverged


def recorded_launch(trajectory: jax.Array) -> Launch:
    """The launch of recorded trajectories (..., T, 10): their first point holds its position,
    velocity and attitude exactly (a launch has no spin)."""
    first = trajectory[..., 0, :]
    return Launch(position=first[..., :3], quat=first[..., 6:10], velocity=first[..., 3:6])


def launch_heading(trajectory: jax.Array) -> jax.Array:
    """(...,) the heading (radians, in the launch yaw's sense) of trajectories' (..., T, 10) first
    point's velocity: the launch's; 0 for a throw that never moved."""
    return heading(trajectory[..., 0, 3:6])


def headed_points(trajectory: jax.Array, toward: jax.Array) -> jax.Array:
    """(..., T, 3) the positions of trajectories (..., T, 10) turned about the vertical through the
    origin until their launch heads ``toward`` (..., radians): where a launch of that heading and
    the same pitch and speed flies, from a launch point above the origin (``turned``)."""
    return yaw_turn(trajectory[..., :3], (toward - launch_heading(trajectory))[..., None])


def turned(trajectory: jax.Array, angle: jax.Array) -> jax.Array:
    """Trajectories (..., T, 10) turned about the vertical through the origin by ``angle`` (...,)
    radians, in the yaw's sense: positions, velocities and attitudes alike. Flights are the same
    turned (no wind, flat ground), so a throw turned by minus its ``launch_heading`` reads the
    same whatever way it was thrown."""
    z_axis = jnp.array([0.0, 0.0, 1.0], trajectory.dtype)
    quat = quat_mul(axis_angle(z_axis, angle)[..., None, :], trajectory[..., 6:10])
    each_point = angle[..., None]
    parts = [yaw_turn(trajectory[..., 0:3], each_point), yaw_turn(trajectory[..., 3:6], each_point), quat]
    return jnp.concatenate(parts, axis=-1)
