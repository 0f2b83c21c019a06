"""The throwing task (the paper's): targets, the agent's state, action scaling and the reward.

Targets are drawn around the origin: radius r ~ U(4, 10) m in the x-y plane, angle alpha ~
U(-30, 30) degrees from the +y axis (positive towards -x, the same sense as the launch yaw), height
z ~ U(0.5, 2.2) m. The launch point is (0, 0, h) with h drawn from ``launch_height`` (a single
value by default: the report's 3 m).

State: ``(z_initial, z_target, d, v, z_1..z_n)``. The paper normalizes ``v = target - launch``
"so its components sum to 1", which is undefined when they cancel; ppt divides by the L1 norm,
so ``v`` keeps its signs and ``|v|_1 = 1``. Missing latents (fewer than n previous throws) are 0.

What else the state may tell of the plane (``TrainConfig.identity``): the paper's VAE latents of
previous throws (``ppt.learn.observation``), or a trivial summary of each (``throw_summary``), or the
design itself (``design_parameters``).

Reward: minus the minimal distance between the plane's COM and the target over the flight. A
diverged throw (non-finite state, which the simulator reports as NaN) gets minus the launch-to-
target distance, the miss of a throw that never left, so no NaN reaches the learner.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ppt.sim.plane import DesignRanges, project_mass_points
from ppt.sim.rotation import heading, yaw_turn
from ppt.sim.throw import ActionBounds, Flight

TASK_FEATURES = 6  # z_initial, z_target, d, v (3)
SUMMARY_FEATURES = 6  # launch velocity (3); x, y of the last valid point; flight time


def _check_interval(name: str, interval: tuple[float, float], low: float, high: float) -> None:
    lo, hi = interval
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f"{name} must be finite with low <= high, got {interval}")
    if not (low <= lo and hi <= high):
        raise ValueError(f"{name} must lie within [{low}, {high}], got {interval}")


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Target and launch distributions (metres, degrees) and the launch bounds of the action."""

    radius: tuple[float, float] = (4.0, 10.0)
    angle: tuple[float, float] = (-30.0, 30.0)
    height: tuple[float, float] = (0.5, 2.2)
    launch_height: tuple[float, float] = (3.0, 3.0)
    bounds: ActionBounds = ActionBounds()

    def __post_init__(self):
        _check_interval("radius", self.radius, 0.5, 50.0)
        _check_interval("angle", self.angle, -90.0, 90.0)
        _check_interval("height", self.height, 0.0, 20.0)
        _check_interval("launch_height", self.launch_height, 0.1, 20.0)


def sample_targets(rng: jax.Array, count: int, config: TaskConfig) -> jax.Array:
    """(count, 3) targets."""
    r_rng, a_rng, z_rng = jax.random.split(rng, 3)
    r = jax.random.uniform(r_rng, (count,), minval=config.radius[0], maxval=config.radius[1])
    alpha = jnp.deg2rad(jax.random.uniform(a_rng, (count,), minval=config.angle[0], maxval=config.angle[1]))
    z = jax.random.uniform(z_rng, (count,), minval=config.height[0], maxval=config.height[1])
    return jnp.stack([-r * jnp.sin(alpha), r * jnp.cos(alpha), z], axis=-1)


def sample_launches(rng: jax.Array, count: int, config: TaskConfig) -> jax.Array:
    """(count, 3) launch points above the origin."""
    h = jax.random.uniform(rng, (count,), minval=config.launch_height[0], maxval=config.launch_height[1])
    return jnp.stack([jnp.zeros_like(h), jnp.zeros_like(h), h], axis=-1)


def bearing(launch: jax.Array, target: jax.Array) -> jax.Array:
    """(...,) the target's heading from the launch (degrees, in the launch yaw's sense: 0 along +y,
    positive towards -x)."""
    return jnp.rad2deg(heading(target - launch))


def task_features(launch: jax.Array, target: jax.Array, frame: str = "world") -> jax.Array:
    """(..., 6): launch height, target height, distance, L1-normalized direction; in the ``target``
    frame the direction of the same target turned about the vertical onto the +y axis, so that
    every bearing reads alike (``TrainConfig.action_frame``)."""
    delta = target - launch
    if frame == "target":
        horizontal = jnp.linalg.norm(delta[..., :2], axis=-1)
        delta = jnp.stack([jnp.zeros_like(horizontal), horizontal, delta[..., 2]], axis=-1)
    distance = jnp.linalg.norm(delta, axis=-1, keepdims=True)
    direction = delta / jnp.maximum(jnp.sum(jnp.abs(delta), axis=-1, keepdims=True), 1e-9)
    return jnp.concatenate([launch[..., 2:3], target[..., 2:3], distance, direction], axis=-1)


def observation(task: jax.Array, latents: jax.Array) -> jax.Array:
    """The agent's state (..., 6 + n * latent) from task features (..., 6) and latents (..., n, latent)."""
    return jnp.concatenate([task, latents.reshape(*latents.shape[:-2], -1)], axis=-1)


def throw_summary(trajectory: jax.Array, mask: jax.Array, interval: float) -> jax.Array:
    """(..., 6) of trajectories (..., T, 10) with masks (..., T): what went in and where it came
    down. The first point's velocity (the launch: its direction and speed), the x and y of the last
    valid point (the touchdown) and the flight time, valid points x ``interval`` (seconds per
    recorded point); zeros where no point is valid (a missing throw). Without the launch a
    touchdown says little of the plane: the launch decides most of where it lands."""
    valid = jnp.sum(mask, axis=-1)
    last = jnp.take_along_axis(trajectory[..., :2], jnp.maximum(valid - 1, 0)[..., None, None], axis=-2)[..., 0, :]
    launch = trajectory[..., 0, 3:6]
    time = (valid * interval)[..., None].astype(trajectory.dtype)
    return jnp.where((valid > 0)[..., None], jnp.concatenate([launch, last, time], axis=-1), 0.0)


def free_coordinates(ranges: DesignRanges) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vertex coordinates that ``ranges`` draws (a (10, 3) mask), their intervals' midpoints
    and half-widths."""
    low, high = ranges.bounds()
    return high > low, (low + high) / 2, (high - low) / 2


def design_slice(ranges: DesignRanges) -> slice:
    """Where a state that holds its plane's design parameters (``design_parameters``: privileged,
    or an estimate of them) holds them: right after the task features."""
    return slice(TASK_FEATURES, TASK_FEATURES + int(free_coordinates(ranges)[0].sum()))


def design_parameters(vertices: jax.Array, ranges: DesignRanges) -> jax.Array:
    """(..., P) a design's free vertex coordinates (..., 10, 3) as offsets from their intervals'
    midpoints in half-widths: -1 to 1 as drawn, up to the folds' asymmetry beyond. P is the
    number of free coordinates of ``ranges``; the z of M and M' follows from the wing, not counted."""
    free, mid, half = free_coordinates(ranges)
    scaled = (vertices - jnp.asarray(mid, vertices.dtype)) / jnp.asarray(np.where(free, half, 1.0), vertices.dtype)
    return scaled[..., free]


def parameter_box(ranges: DesignRanges) -> tuple[np.ndarray, np.ndarray]:
    """(P,) twice: the lowest and highest ``design_parameters`` that ``ranges`` draws, -1 and 1 widened
    by the folds' asymmetry (a folded design's two sides may differ by that much)."""
    free, _, half = free_coordinates(ranges)
    margin = (ranges.asymmetry / half[free]) if ranges.mode == "folded" else np.zeros(int(free.sum()))
    return -1 - margin, 1 + margin


def parameters_to_vertices(theta: jax.Array, ranges: DesignRanges) -> jax.Array:
    """Designs' vertices (..., 10, 3) of parameters (..., P) in half-widths: the inverse of
    ``design_parameters`` (coordinates the ranges do not draw at their midpoints, M and M' on the wing)."""
    free, mid, half = free_coordinates(ranges)
    dtype = theta.dtype
    base = jnp.broadcast_to(jnp.asarray(mid, dtype), (*theta.shape[:-1], *mid.shape))
    rows, cols = np.nonzero(free)
    vertices = base.at[..., rows, cols].add(theta * jnp.asarray(half[rows, cols], dtype))
    return project_mass_points(vertices)


def scale_action(action: jax.Array, bounds: ActionBounds) -> jax.Array:
    """Policy actions in [-1, 1] (..., 3) -> pitch (deg), yaw (deg), speed (m/s)."""
    low, high = jnp.asarray(bounds.low, action.dtype), jnp.asarray(bounds.high, action.dtype)
    return low + (jnp.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (high - low)


def action_of(physical: jax.Array, bounds: ActionBounds) -> jax.Array:
    """``scale_action`` undone: pitch (deg), yaw (deg), speed (m/s) (..., 3) -> actions, [-1, 1] inside
    the bounds and beyond them outside (not clipped: a launch no action reaches reads as such)."""
    low, high = jnp.asarray(bounds.low, physical.dtype), jnp.asarray(bounds.high, physical.dtype)
    return 2.0 * (physical - low) / (high - low) - 1.0


def world_action(
    action: jax.Array, launch: jax.Array, target: jax.Array, bounds: ActionBounds, frame: str
) -> jax.Array:
    """Policy actions in [-1, 1] (..., 3) from launch points at targets (..., 3) -> pitch (deg), yaw
    in the world (deg), speed (m/s): in the ``target`` frame the yaw is counted from the target's
    bearing (``TrainConfig.action_frame``), so the world's is that plus the bearing."""
    physical = scale_action(action, bounds)
    return physical if frame == "world" else physical.at[..., 1].add(bearing(launch, target))


def _path_gaps(points: jax.Array, mask: jax.Array, target: jax.Array):
    """From ``target`` to the launch point and to each segment's nearest point of a path: the
    vectors (..., 3) and (..., T - 1, 3) and their lengths, an invalid segment's infinite."""
    a, b = points[..., :-1, :], points[..., 1:, :]
    ab, at = b - a, target[..., None, :] - a
    t = jnp.clip(jnp.sum(at * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    back = at - t[..., None] * ab  # from each segment's nearest point back to the target
    first_back = target - points[..., 0, :]
    gap = jnp.where(mask[..., 1:], jnp.linalg.norm(back, axis=-1), jnp.inf)
    return -first_back, -back, jnp.linalg.norm(first_back, axis=-1), gap


def path_distance(points: jax.Array, mask: jax.Array, target: jax.Array) -> jax.Array:
    """(...,) the least distance from ``target`` (..., 3) to the polyline through the valid points
    (..., T, 3) of a trajectory (masks (..., T), a prefix): the reward's miss recomputed from a
    stored trajectory for any target. Between two recorded points the flight is taken as straight,
    so this differs from the per-step miss by up to the path's sagitta over one record interval,
    either way (a chord passes nearer or farther than the arc; centimetres at most for a glide).
    A throw with one valid point is that point's distance, and so is one with none (which no
    flight records: its launch point is always valid)."""
    _, _, first, gap = _path_gaps(points, mask, target)
    return jnp.minimum(first, jnp.min(gap, axis=-1))


def path_offset(points: jax.Array, mask: jax.Array, target: jax.Array) -> jax.Array:
    """(..., 3) from ``target`` (..., 3) to the nearest point of the polyline of ``path_distance``
    (its length, up to rounding): which way the throw missed, as well as by how much."""
    first, to_segment, first_gap, gap = _path_gaps(points, mask, target)
    k = jnp.argmin(gap, axis=-1)[..., None, None]
    nearest = jnp.take_along_axis(to_segment, k, axis=-2)[..., 0, :]
    return jnp.where((first_gap <= jnp.min(gap, axis=-1))[..., None], first, nearest)


def miss_vectors(points: jax.Array, mask: jax.Array, launch: jax.Array, target: jax.Array, frame: str) -> jax.Array:
    """(..., 3) from targets (..., 3) to the nearest point of paths (..., T, 3) with masks (..., T)
    (``path_offset``), in the action ``frame``: in the ``target`` frame turned as the target is onto
    the +y axis, so that a miss to the left reads alike at every bearing."""
    offset = path_offset(points, mask, target)
    return offset if frame == "world" else yaw_turn(offset, -heading(target - launch))


def reward(flight: Flight, task: jax.Array) -> jax.Array:
    """(B,) minus the miss distance; a diverged throw misses by the launch-to-target distance."""
    return -jnp.where(flight.diverged, task[..., 2], flight.min_distance)
