"""A search baseline: the best miss any action on a grid achieves, per design and target.

Throws every action of a (pitch, yaw, speed) grid once per design, then for each target takes
the smallest distance between the target and the recorded trajectories (point-to-segment, so
it does not depend on the recording interval much). It needs no learning, so it tells what a
design allows: a target it cannot approach is out of that plane's reach, whatever the agent.
It is an upper bound on the best miss (a finer grid can only do better).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ppt.model import Fleet, PhysicsConfig, build_fleet
from ppt.plane import DesignRanges, PlaneDesign, sample_designs
from ppt.task import TaskConfig, sample_targets
from ppt.throw import ActionBounds, FlightConfig, launch_from_action, throw


def action_grid(bounds: ActionBounds, shape: tuple[int, int, int] = (14, 19, 13)) -> jax.Array:
    """(P * Y * S, 3) actions in physical units spanning the bounds."""
    axes = [np.linspace(lo, hi, k) for (lo, hi), k in zip((bounds.pitch, bounds.yaw, bounds.speed), shape)]
    return jnp.asarray(np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1), jnp.float32)


def segment_distance(points: jax.Array, mask: jax.Array, target: jax.Array) -> jax.Array:
    """Min distance (...) from target (3,) to the polyline points (..., T, 3) over valid segments."""
    a, b = points[..., :-1, :], points[..., 1:, :]
    ab = b - a
    t = jnp.clip(jnp.sum((target - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    d = jnp.linalg.norm(a + t[..., None] * ab - target, axis=-1)
    return jnp.min(jnp.where(mask[..., 1:], d, jnp.inf), axis=-1)


def best_miss(
    fleet: Fleet,
    targets: jax.Array,
    launch: jax.Array,
    actions: jax.Array,
    flight: FlightConfig = FlightConfig(),
    group: int = 1,
) -> jax.Array:
    """(D, N) best grid miss for each design of ``fleet`` and each target (N, 3), one launch point.

    ``group`` designs are thrown together (group * actions planes per batch: more for a GPU).
    """
    count, designs = actions.shape[0], fleet.num_designs
    groups = -(-designs // group)
    index = jnp.minimum(jnp.arange(groups * group), designs - 1).reshape(groups, group)

    def one_group(idx):
        worlds = fleet.take(jnp.repeat(idx, count))
        tiled = jnp.tile(actions, (group, 1))
        result = throw(worlds, launch_from_action(tiled, launch), jnp.zeros(3, actions.dtype), flight)
        points = result.trajectory[..., :3].reshape(group, count, -1, 3)
        mask = result.mask.reshape(group, count, -1)
        return jax.vmap(lambda tg: jnp.min(segment_distance(points, mask, tg), axis=1), out_axes=1)(targets)

    return jax.lax.map(one_group, index).reshape(groups * group, -1)[:designs]


def usable_designs(
    rng: jax.Array,
    count: int,
    ranges: DesignRanges,
    physics: PhysicsConfig,
    task_config: TaskConfig,
    threshold: float,
    grid: tuple[int, int, int],
    targets: int = 32,
    candidates: int = 16,
    max_candidates: int = 4096,
) -> tuple[PlaneDesign, dict]:
    """``count`` designs from ``ranges`` whose median best grid miss over random targets is below
    ``threshold`` metres: the designs that can hit the task's targets at all (the parameter-range
    search's answer, as a filter). Draws ``candidates`` at a time; returns the designs and what
    the filter saw. Deterministic in ``rng``.
    """
    goal_rng, rng = jax.random.split(rng)
    goals = sample_targets(goal_rng, targets, task_config)
    launch = jnp.array([0.0, 0.0, float(np.mean(task_config.launch_height))])
    actions = action_grid(task_config.bounds, grid)
    score = jax.jit(best_miss, static_argnums=(4, 5))
    kept, seen, medians = [], 0, []
    while sum(len(k) for k in kept) < count:
        if seen >= max_candidates:
            raise ValueError(
                f"only {sum(len(k) for k in kept)} of {seen} designs reach the targets within {threshold} m; "
                "widen the threshold or change the ranges"
            )
        rng, draw = jax.random.split(rng)
        batch = sample_designs(draw, candidates, ranges)
        miss = np.asarray(score(build_fleet(batch, physics), goals, launch, actions, FlightConfig(), candidates))
        median = np.median(miss, axis=1)
        medians.extend(median.tolist())
        kept.append(np.asarray(batch.vertices)[median < threshold])
        seen += candidates
    vertices = np.concatenate(kept)[:count]
    return PlaneDesign(vertices=jnp.asarray(vertices, batch.vertices.dtype)), {
        "candidates": seen, "accepted": int(np.sum(np.asarray(medians) < threshold)), "median_best_miss": medians,
    }  # fmt: skip
