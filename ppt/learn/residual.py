"""A plane's own previous throws, turned to the launch at hand, correcting the critics' predicted miss.

Flights are the same turned about the vertical through the launch (no wind, flat ground, launches
above the origin; ``ppt.sim.throw.turned``). So a previous throw of the plane, its path turned to
the heading of a launch being weighed, is exactly where a launch of that heading and of the
previous throw's pitch and speed flies; scored against the current target, it is a true outcome of
this plane for that launch. The outcome critics' prediction for the same state and launch is off
by a residual: what they did not learn of this plane, or what its history did not tell them. For
launches of nearly the same pitch and speed the residual is nearly the same, so ``correction``
adds the previous throws' residuals, weighted by a Gaussian of their distance to the launch in
pitch and speed, to the critics' prediction while the launch is refined
(``ppt.learn.sac.refine_to_zero_outcome``). It reads only the agent's own history of the plane:
no simulator, nothing the agent did not see.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ppt.learn import replay as rb
from ppt.learn import sac, task
from ppt.learn.config import TrainConfig
from ppt.sim.rotation import yaw_turn
from ppt.sim.throw import launch_heading

# The weight of a residual of zero beside the throws' own, in throws: a lone throw of another pitch
# and speed corrects little, and with no previous throw there is no correction.
PRIOR_WEIGHT = 0.1


class Previous(NamedTuple):
    """The n previous throws of each of N episodes, as the replay holds them."""

    trajectory: jax.Array  # (N, n, T, F)
    mask: jax.Array  # (N, n, T)
    available: jax.Array  # (N, n)
    action: jax.Array  # (N, n, A) the actions that launched them, in [-1, 1]


def previous_throws(replay: rb.Replay, history: jax.Array) -> Previous:
    """The throws of histories (N, n) of ids (``rb.lookup``) with the actions that launched them."""
    trajectory, mask, available = rb.lookup(replay, history)
    return Previous(trajectory, mask, available, replay.action[rb.slots_of(replay, history)])


def turned_misses(previous: Previous, heading: jax.Array, launch: jax.Array, target: jax.Array, frame: str):
    """(N, n, 3) the miss vectors (``task.miss_vectors``, in ``frame``) at targets (N, 3) from launch
    points (N, 3) of the previous throws' paths turned to world headings (N,) radians."""
    angle = heading[:, None, None] - launch_heading(previous.trajectory)[..., None]  # (N, n, 1)
    points = yaw_turn(previous.trajectory[..., :3], angle)
    return task.miss_vectors(points, previous.mask, launch[:, None], target[:, None], frame)


def correction(
    sac_state: sac.SACState,
    obs: jax.Array,
    previous: Previous,
    launch: jax.Array,
    target: jax.Array,
    config: TrainConfig,
) -> Callable[[jax.Array], jax.Array]:
    """Actions (N, A) -> (N, K): the residuals of the outcome critics' prediction at states (N, O)
    for the previous throws turned to each action's heading, weighted by a Gaussian of
    ``config.residual_width`` (action units) in pitch and speed from the action."""
    N, n = previous.available.shape
    width = config.residual_width

    def residual(action: jax.Array) -> jax.Array:
        physical = task.world_action(action, launch, target, config.task.bounds, config.action_frame)
        actual = turned_misses(previous, jnp.deg2rad(physical[:, 1]), launch, target, config.action_frame)
        tried = previous.action.at[..., 1].set(action[:, None, 1])  # their pitch and speed, this heading
        states = jnp.broadcast_to(obs[:, None], (N, n, obs.shape[-1])).reshape(N * n, -1)
        predicted = sac.predicted_outcome(sac_state, states, tried.reshape(N * n, -1), config.sac).reshape(N, n, -1)
        apart = (tried - action[:, None])[..., ::2]  # pitch and speed
        weight = previous.available * jnp.exp(-0.5 * jnp.sum(apart**2, axis=-1) / width**2)  # (N, n)
        off = jnp.where(weight[..., None] > 0, actual - predicted, 0.0)  # an empty slot's path is no throw
        return jnp.sum(weight[..., None] * off, axis=1) / (PRIOR_WEIGHT + jnp.sum(weight, axis=1))[:, None]

    return residual
