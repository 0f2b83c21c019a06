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

Where the state holds the plane's parameters, the same throws can also correct the plane itself:
``fitted_states`` moves those parameters until the critics' predictions explain the throws
(a ridge keeping them near where they were), so that what the critics learned of how planes
differ corrects launches far from any previous one, too.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ppt.learn import replay as rb
from ppt.learn import sac, task
from ppt.learn.config import TrainConfig
from ppt.sim.throw import headed_points

# The weight of a residual of zero beside the throws' own, in throws: a lone throw of another pitch
# and speed corrects little, and with no previous throw there is no correction.
PRIOR_WEIGHT = 0.1
# The longest step of the plane's fit (design half-widths): a plane a few throws tell poorly moves a little at a time.
FIT_STEP = 0.5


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
    points = headed_points(previous.trajectory, heading[:, None])
    return task.miss_vectors(points, previous.mask, launch[:, None], target[:, None], frame)


def at_heading(previous: Previous, action: jax.Array, launch: jax.Array, target: jax.Array, config: TrainConfig):
    """The previous throws launched at the heading of actions (N, A): their actions (N, n, A), of
    their own pitch and speed and the action's yaw, and their true outcomes (N, n, K) at the
    targets (``turned_misses`` in ``config.action_frame``, as the critics regress them)."""
    physical = task.world_action(action, launch, target, config.task.bounds, config.action_frame)
    actual = turned_misses(previous, jnp.deg2rad(physical[:, 1]), launch, target, config.action_frame)
    return previous.action.at[..., 1].set(action[:, None, 1]), actual


def _predicted(sac_state: sac.SACState, obs: jax.Array, actions: jax.Array, config: TrainConfig) -> jax.Array:
    """(n, K) the critics' prediction at one state (O,) for actions (n, A)."""
    return sac.predicted_outcome(
        sac_state, jnp.broadcast_to(obs, (actions.shape[0], obs.shape[-1])), actions, config.sac
    )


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
    ``config.planner.residual_width`` (action units) in pitch and speed from the action."""
    width = config.planner.residual_width

    def residual(action: jax.Array) -> jax.Array:
        tried, actual = at_heading(previous, action, launch, target, config)
        predicted = jax.vmap(functools.partial(_predicted, sac_state, config=config))(obs, tried)
        apart = (tried - action[:, None])[..., ::2]  # pitch and speed
        weight = previous.available * jnp.exp(-0.5 * jnp.sum(apart**2, axis=-1) / width**2)  # (N, n)
        off = jnp.where(weight[..., None] > 0, actual - predicted, 0.0)  # an empty slot's path is no throw
        return jnp.sum(weight[..., None] * off, axis=1) / (PRIOR_WEIGHT + jnp.sum(weight, axis=1))[:, None]

    return residual


def fitted_states(
    sac_state: sac.SACState,
    obs: jax.Array,
    previous: Previous,
    launch: jax.Array,
    target: jax.Array,
    action: jax.Array,
    config: TrainConfig,
) -> jax.Array:
    """States (N, O) whose plane (``task.design_slice``: the estimate, or the truth) is moved by
    ``fit_plane`` to explain the previous throws launched at the heading of actions (N, A), as
    ``at_heading`` flies them: the critics, which learned how outcomes change with the plane, then
    read the whole plane from its throws, not only the launches near them (``correction``)."""
    tried, actual = at_heading(previous, action, launch, target, config)
    return fit_plane(sac_state, obs, tried, actual, previous.available, config)


def fit_plane(
    sac_state: sac.SACState,
    obs: jax.Array,
    tried: jax.Array,
    actual: jax.Array,
    available: jax.Array,
    config: TrainConfig,
) -> jax.Array:
    """States (N, O) after ``config.planner.fit_steps`` Gauss-Newton steps on their plane parts (P,) over
    the squared residuals of the critics' predictions for actions ``tried`` (N, n, A) against
    outcomes ``actual`` (N, n, K) where ``available`` (N, n), plus ``config.planner.fit_prior`` times the
    squared distance (design half-widths) from where the plane started. Each step at most
    ``FIT_STEP`` long; with no throw available the state is unchanged."""
    part = task.design_slice(config.ranges)
    ridge = jnp.sqrt(config.planner.fit_prior)

    def residuals(plane, o, tr, act, avail):  # (P,), (O,), (n, A), (n, K), (n,) -> (n K + P,)
        off = jnp.where(avail[:, None], _predicted(sac_state, o.at[part].set(plane), tr, config) - act, 0.0)
        return jnp.concatenate([off.reshape(-1), ridge * (plane - o[part])])

    def step(plane, _):
        r = jax.vmap(residuals)(plane, obs, tried, actual, available)
        J = jax.vmap(jax.jacfwd(residuals))(plane, obs, tried, actual, available)  # (N, n K + P, P)
        JtJ = jnp.einsum("nrp,nrq->npq", J, J)
        delta = -jnp.linalg.solve(JtJ, jnp.einsum("nrp,nr->np", J, r)[..., None])[..., 0]
        length = jnp.linalg.norm(delta, axis=-1, keepdims=True)
        return plane + delta * jnp.minimum(1.0, FIT_STEP / jnp.maximum(length, 1e-12)), None

    return obs.at[:, part].set(jax.lax.scan(step, obs[:, part], None, length=config.planner.fit_steps)[0])
