"""The best launch: how close any launch gets to a target, per (design, launch point, target).

Three stages, each batched over every (design, launch, target) pair as one ``throw`` call:

1. a grid of (pitch, yaw, speed) launches, thrown once per design and shared by all of its
   targets; each target takes the grid launch whose recorded trajectory passes nearest
   (point-to-segment, so the recording interval matters little);
2. the cross-entropy method (CEM) over the three launch numbers, started at the grid's launch
   and scored like the reward: the minimal COM-target distance over every physics step, a
   diverged throw missing by the launch-to-target distance (``ppt.learn.task.reward``);
3. Adam steps on the gradient of that miss through the simulator, from CEM's best. The flight is
   a ``while_loop``, which reverse mode cannot differentiate; with three inputs forward mode
   (one ``jvp`` per launch number) is the cheaper choice anyway.

Every stage keeps its best-so-far, so none returns a worse launch than it started from. The
result is an achievable miss: an upper bound on the best launch's, which a longer search can
only lower; it is not a floor for an agent. A target the best launch cannot approach is out of
that plane's reach, whatever the agent. ``usable_designs`` turns the grid into a design filter.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from ppt.learn import task
from ppt.learn.task import TaskConfig
from ppt.sim.model import Fleet, build_fleet
from ppt.sim.plane import DesignRanges, PlaneDesign, sample_designs
from ppt.sim.throw import ActionBounds, FlightConfig, launch_from_action, throw

DISTANCE_CHUNK = 1 << 22  # grid-distance elements per pair batch: bounds the memory of stage 1


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """How hard ``best_launch`` searches.

    grid: (pitch, yaw, speed) points of stage 1, spanning the bounds.
    population, elites, iterations: CEM's samples per pair and iteration, the best of them that
      set the next mean and spread, and its iterations (0: no CEM).
    spread: CEM's initial standard deviation, in grid steps (the grid's launch is that far from the best).
    gradient_steps, learning_rate: Adam steps on the miss's gradient (0: none), with the
      learning rate in units of each bound's width.
    """

    grid: tuple[int, int, int] = (5, 7, 5)
    population: int = 8
    elites: int = 2
    iterations: int = 2
    spread: float = 0.5
    gradient_steps: int = 0
    learning_rate: float = 0.005

    def __post_init__(self):
        if min(self.grid) < 1:
            raise ValueError(f"grid needs >= 1 point per axis, got {self.grid}")
        if not (1 <= self.elites <= self.population):
            raise ValueError(f"elites must be in [1, population], got {self.elites} of {self.population}")
        if self.iterations < 0 or self.gradient_steps < 0:
            raise ValueError("iterations and gradient_steps must be >= 0")
        if not (self.spread > 0 and self.learning_rate > 0):
            raise ValueError("spread and learning_rate must be > 0")


# The CPU's evaluation (20 designs x 1,800 pairs): about 12,500 throws; 115 s on 2 shared cores (load 5).
CHEAP = SearchConfig(grid=(5, 7, 5), population=4, elites=1, iterations=1)
# A CPU's range search: a finer grid and three CEM rounds, about 2,000 grid throws per design and 150 per pair.
MEDIUM = SearchConfig(grid=(12, 15, 11), population=16, elites=4, iterations=3)
# For a GPU: about 760,000 throws and 8 forward-mode gradient steps per pair at that size.
THOROUGH = SearchConfig(grid=(14, 19, 13), population=64, elites=8, iterations=6, gradient_steps=8, learning_rate=0.01)


@struct.dataclass
class BestLaunch:
    """Per pair (E,): the best launch's miss and action, and the miss after each stage (all
    scored like the reward, so ``grid_miss >= cem_miss >= miss``)."""

    miss: jax.Array  # (E,) metres
    action: jax.Array  # (E, 3) pitch deg, yaw deg, speed m/s
    grid_miss: jax.Array  # (E,)
    cem_miss: jax.Array  # (E,)


def action_grid(bounds: ActionBounds, shape: tuple[int, int, int] = (14, 19, 13)) -> jax.Array:
    """(P * Y * S, 3) actions in physical units spanning the bounds."""
    axes = [np.linspace(lo, hi, k) for (lo, hi), k in zip((bounds.pitch, bounds.yaw, bounds.speed), shape)]
    return jnp.asarray(np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1), jnp.float32)


def launch_miss(
    fleet: Fleet,
    design: jax.Array,
    launch: jax.Array,
    target: jax.Array,
    action: jax.Array,
    bounds: ActionBounds,
    flight: FlightConfig,
) -> jax.Array:
    """(B,) the reward's miss of action (B, 3) for design (B,), launch (B, 3), target (B, 3)."""
    result = throw(fleet.take(design), launch_from_action(action, launch, bounds), target, flight)
    return -task.reward(result, task.task_features(launch, target))


def grid_flights(
    fleet: Fleet, actions: jax.Array, launch: jax.Array, bounds: ActionBounds, flight: FlightConfig
) -> tuple[jax.Array, jax.Array]:
    """Every design's flights of actions (G, 3) from launch (3,): points (D, G, T, 3), mask (D, G, T)."""
    count, designs = actions.shape[0], fleet.num_designs
    worlds = fleet.take(jnp.repeat(jnp.arange(designs), count))
    result = throw(worlds, launch_from_action(jnp.tile(actions, (designs, 1)), launch, bounds), jnp.zeros(3), flight)
    return result.trajectory[..., :3].reshape(designs, count, -1, 3), result.mask.reshape(designs, count, -1)


def best_miss(
    fleet: Fleet,
    targets: jax.Array,
    launch: jax.Array,
    actions: jax.Array,
    bounds: ActionBounds,
    flight: FlightConfig = FlightConfig(),
) -> jax.Array:
    """(D, N) the grid's best point-to-segment miss for each design and target (N, 3), one launch (3,).

    ``actions`` must lie in ``bounds`` (``action_grid(bounds, ...)``): launches are clipped to them.
    """
    points, mask = grid_flights(fleet, actions, launch, bounds, flight)
    return jax.vmap(lambda tg: jnp.min(task.path_distance(points, mask, tg), axis=1), out_axes=1)(targets)


def grid_launch(
    fleet: Fleet,
    design: jax.Array,
    launch: jax.Array,
    target: jax.Array,
    bounds: ActionBounds,
    flight: FlightConfig,
    shape: tuple[int, int, int],
) -> tuple[jax.Array, jax.Array]:
    """Stage 1 per pair: the grid action (E, 3) whose trajectory passes nearest, and that distance (E,).

    The grid is thrown once per design, from the highest launch point: a lower launch flies the
    same path shifted down (the air and gravity are the same everywhere), up to where it meets
    the ground, so its points below ground are dropped.
    """
    actions = action_grid(bounds, shape)
    top = launch[jnp.argmax(launch[:, 2])]
    points, mask = grid_flights(fleet, actions, top, bounds, flight)

    def one(pair):
        d, shift, goal = pair
        path = points[d] + shift
        return task.path_distance(path, mask[d] & (path[..., 2] >= 0), goal)  # (G,)

    chunk = max(1, DISTANCE_CHUNK // (actions.shape[0] * points.shape[2]))
    distance = jax.lax.map(one, (design, launch - top, target), batch_size=min(chunk, design.shape[0]))
    return actions[jnp.argmin(distance, axis=1)], jnp.min(distance, axis=1)


def _units(bounds: ActionBounds) -> tuple[jax.Array, jax.Array]:
    return jnp.asarray(bounds.low, jnp.float32), jnp.asarray(bounds.high - bounds.low, jnp.float32)


def cem(
    fleet: Fleet,
    design: jax.Array,
    launch: jax.Array,
    target: jax.Array,
    start: jax.Array,
    start_miss: jax.Array,
    bounds: ActionBounds,
    flight: FlightConfig,
    config: SearchConfig,
    rng: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Stage 2: the best action (E, 3) CEM finds from ``start`` (E, 3) and its miss (E,), never worse
    than ``start_miss``. Samples are clipped to the bounds; each iteration is one throw of E x P planes."""
    low, width = _units(bounds)
    E, P, K = start.shape[0], config.population, config.elites
    tile = lambda x: jnp.repeat(x, P, axis=0)  # noqa: E731
    pairs = (tile(design), tile(launch), tile(target))

    def iteration(carry, key):
        mean, std, best_u, best = carry
        u = jnp.clip(mean[:, None] + std[:, None] * jax.random.normal(key, (E, P, 3)), 0.0, 1.0)
        miss = launch_miss(fleet, *pairs, (low + u * width).reshape(-1, 3), bounds, flight).reshape(E, P)
        order = jnp.argsort(miss, axis=1)[:, :K]
        elite = jnp.take_along_axis(u, order[..., None], axis=1)  # (E, K, 3)
        top = jnp.take_along_axis(miss, order[:, :1], axis=1)[:, 0]
        better = top < best
        best_u = jnp.where(better[:, None], elite[:, 0], best_u)
        return (jnp.mean(elite, 1), jnp.std(elite, 1) + 1e-3, best_u, jnp.where(better, top, best)), None

    u0 = (start - low) / width
    step = 1.0 / jnp.maximum(jnp.asarray(config.grid, u0.dtype) - 1, 1)
    init = (u0, jnp.broadcast_to(config.spread * step, u0.shape), u0, start_miss)
    (_, _, best_u, best), _ = jax.lax.scan(iteration, init, jax.random.split(rng, config.iterations))
    return low + best_u * width, best


def gradient_descent(
    fleet: Fleet,
    design: jax.Array,
    launch: jax.Array,
    target: jax.Array,
    start: jax.Array,
    start_miss: jax.Array,
    bounds: ActionBounds,
    flight: FlightConfig,
    config: SearchConfig,
) -> tuple[jax.Array, jax.Array]:
    """Stage 3: Adam on the miss's gradient from ``start`` (E, 3); the best action met and its miss
    (E,), never worse than ``start_miss``. Pairs are independent, so one forward-mode pass per
    launch number gives every pair's gradient."""
    low, width = _units(bounds)
    optimizer = optax.adam(config.learning_rate)
    miss_of = lambda u: launch_miss(fleet, design, launch, target, low + u * width, bounds, flight)  # noqa: E731
    basis = jnp.broadcast_to(jnp.eye(3, dtype=start.dtype)[:, None], (3, *start.shape))

    def step(carry, _):
        u, opt_state, best_u, best = carry
        miss, grad = jax.vmap(lambda t: jax.jvp(miss_of, (u,), (t,)), out_axes=(None, 1))(basis)  # (E,), (E, 3)
        better = miss < best
        best_u, best = jnp.where(better[:, None], u, best_u), jnp.where(better, miss, best)
        # A pair whose gradient is undefined (NaN) stays where it is.
        updates, opt_state = optimizer.update(jnp.nan_to_num(grad), opt_state)
        return (jnp.clip(u + updates, 0.0, 1.0), opt_state, best_u, best), None

    u0 = (start - low) / width
    init = (u0, optimizer.init(u0), u0, start_miss)
    (_, _, best_u, best), _ = jax.lax.scan(step, init, None, length=config.gradient_steps)
    return low + best_u * width, best


def best_launch(
    fleet: Fleet,
    design: jax.Array,
    launch: jax.Array,
    target: jax.Array,
    bounds: ActionBounds,
    flight: FlightConfig,
    config: SearchConfig,
    rng: jax.Array,
) -> BestLaunch:
    """The best launch found for each pair: design (E,) of ``fleet``, launch (E, 3), target (E, 3).

    Grid, then CEM, then gradient steps (see the module doc); pure, jittable with ``bounds``,
    ``flight`` and ``config`` static, deterministic in ``rng``. The miss is an achievable one,
    scored exactly like the reward.
    """
    args = (fleet, design, launch, target)
    start, _ = grid_launch(*args, bounds, flight, config.grid)
    grid_miss = launch_miss(*args, start, bounds, flight)
    action, cem_miss = cem(*args, start, grid_miss, bounds, flight, config, rng)
    if config.gradient_steps:
        action, miss = gradient_descent(*args, action, cem_miss, bounds, flight, config)
    else:
        miss = cem_miss
    return BestLaunch(miss=miss, action=action, grid_miss=grid_miss, cem_miss=cem_miss)


def best_launch_episodes(
    fleet: Fleet,
    design: jax.Array,
    launch: jax.Array,
    target: jax.Array,
    bounds: ActionBounds,
    flight: FlightConfig,
    config: SearchConfig,
    rng: jax.Array,
) -> BestLaunch:
    """``best_launch`` of evaluation episodes: design (E,), launch and target (T, E, 3) -> fields
    (T, E, ...), every throw of every episode as one search (``ppt.learn.evaluation.evaluation_tasks``)."""
    throws = launch.shape[0]
    found = best_launch(
        fleet, jnp.tile(design, throws), launch.reshape(-1, 3), target.reshape(-1, 3), bounds, flight, config, rng
    )
    return jax.tree.map(lambda x: x.reshape(throws, -1, *x.shape[1:]), found)


# The design filter's grid of launches (pitch x yaw x speed), ``THOROUGH``'s: the paper preset's
# filter (``ppt.config.REACHABLE``) searched with it, the only grid a preset ever gave it.
FILTER_GRID = (14, 19, 13)


def usable_designs(
    rng: jax.Array,
    count: int,
    ranges: DesignRanges,
    task_config: TaskConfig,
    threshold: float,
    grid: tuple[int, int, int] = FILTER_GRID,
    targets: int = 32,
    candidates: int = 16,
    max_candidates: int = 4096,
    flight: FlightConfig = FlightConfig(),
    progress: bool = False,
) -> tuple[PlaneDesign, dict]:
    """``count`` designs from ``ranges`` whose median miss by the best of a ``grid`` of launches
    (stage 1) over ``targets`` launches and targets of the task, drawn afresh for every candidate, is below ``threshold`` metres: the
    designs that can reach the task's targets at all. Fresh draws per design, because a fixed set
    of targets passes designs that happen to suit it. Draws ``candidates`` at a time (a line per
    batch on stderr with ``progress``); returns the designs and what the filter saw. Deterministic
    in ``rng``.
    """
    design = jnp.repeat(jnp.arange(candidates), targets)
    score = jax.jit(grid_launch, static_argnums=(4, 5, 6))
    kept, medians, started = [], [], time.perf_counter()
    while sum(len(k) for k in kept) < count:
        if len(medians) >= max_candidates:
            raise ValueError(
                f"only {sum(len(k) for k in kept)} of {len(medians)} designs reach the targets within {threshold} m; "
                "widen the threshold or change the ranges"
            )
        rng, draw, l_rng, t_rng = jax.random.split(rng, 4)
        batch = sample_designs(draw, candidates, ranges)
        launch = task.sample_launches(l_rng, candidates * targets, task_config)
        goal = task.sample_targets(t_rng, candidates * targets, task_config)
        _, miss = score(build_fleet(batch), design, launch, goal, task_config.bounds, flight, grid)
        median = np.median(np.asarray(miss).reshape(candidates, targets), axis=1)
        medians.extend(median.tolist())
        kept.append(np.asarray(batch.vertices)[median < threshold])
        if progress:
            accepted = sum(len(k) for k in kept)
            print(f"design filter: {accepted}/{count} accepted of {len(medians)} candidates, "
                  f"{time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)  # fmt: skip
    vertices = np.concatenate(kept)[:count]
    return PlaneDesign(vertices=jnp.asarray(vertices, batch.vertices.dtype)), {
        "candidates": len(medians), "accepted": int(np.sum(np.asarray(medians) < threshold)),
        "median_best_miss": medians,
    }  # fmt: skip
