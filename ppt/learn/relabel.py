"""Policy actions and the throws they launch, and stored throws aimed at new targets.

An action in [-1, 1] becomes a launch (``launch_of``, ``fly``) in ``config.action_frame``, and a
stored throw's launch reads back as the action that would have launched it at another target
(``frame_yaw``). A throw's flight does not depend on its target, so a stored state tells its target
(``stored_targets``) and its trajectory scores its launch against any other (``relabel``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ppt.learn import replay as rb
from ppt.learn import task
from ppt.learn.config import TrainConfig
from ppt.sim.model import Fleet
from ppt.sim.rotation import yaw_turn
from ppt.sim.throw import Flight, Launch, launch_from_action, launch_heading, throw

ACTION_DIM = 3


class Relabelled(NamedTuple):
    """Transitions (N,) of ``relabel``: state task features, actions, rewards and the targets aimed at."""

    features: jax.Array  # (N, task_dim)
    action: jax.Array  # (N, 3)
    reward: jax.Array  # (N,)
    target: jax.Array  # (N, 3)


def stored_launches(features: jax.Array) -> jax.Array:
    """(N, 3) the launch points of stored states (N, S): above the origin (``task.sample_launches``),
    at the launch height their task features begin with."""
    height = features[:, 0]
    return jnp.stack([jnp.zeros_like(height), jnp.zeros_like(height), height], axis=-1)


def stored_targets(features: jax.Array, action: jax.Array, trajectory: jax.Array, config: TrainConfig) -> jax.Array:
    """(N, 3) the targets that stored states were aimed at, read from their task features (N, S),
    actions (N, 3) and trajectories (N, T >= 1, F): the distance and direction give the vector from
    the launch to the target, and in the ``target`` frame the launch's heading less its yaw action
    gives the bearing it was turned by."""
    launch = stored_launches(features)
    direction = features[:, 3 : task.TASK_FEATURES]
    delta = direction * (features[:, 2] / jnp.maximum(jnp.linalg.norm(direction, axis=-1), 1e-12))[:, None]
    if config.action_frame == "target":
        yaw = jnp.deg2rad(task.scale_action(action, config.task.bounds)[:, 1])
        delta = yaw_turn(delta, launch_heading(trajectory) - yaw)
    return launch + delta


def relabel(replay: rb.Replay, slots: jax.Array, rng: jax.Array | None, config: TrainConfig) -> Relabelled:
    """The transitions in ``slots`` (N,), a ``config.relabel`` fraction of them aimed at new
    targets from the task's distribution (none without ``rng``: the stored ones).

    A throw's flight does not depend on its target, so its stored trajectory says what its launch
    would have scored against any target (``task.path_distance``); the next state does not depend
    on it either (a new throw's target, or none). Launches are above the origin (``sample_launches``),
    so the stored launch height is the whole launch. A diverged throw (none in training so far) is
    scored on the points it recorded before it diverged. In the ``target`` frame a new target
    turns the yaw that the stored launch is read as (``frame_yaw``); a throw that no yaw within
    the bounds would read as keeps its stored target.
    """
    features, action, reward = replay.task[slots], replay.action[slots], replay.reward[slots]
    stored = stored_targets(features, action, replay.trajectory[slots, :1], config)
    if config.relabel == 0.0 or rng is None:
        return Relabelled(features, action, reward, stored)
    pick_rng, target_rng = jax.random.split(rng)
    N = slots.shape[0]
    points, mask = replay.trajectory[slots, :, :3], replay.mask[slots]
    target = task.sample_targets(target_rng, N, config.task)
    launch = stored_launches(features)
    miss = task.path_distance(points, mask, target)
    new = features.at[:, : task.TASK_FEATURES].set(task.task_features(launch, target, config.action_frame))
    swap = jax.random.uniform(pick_rng, (N,)) < config.relabel
    if config.action_frame == "target":
        yaw = frame_yaw(replay.trajectory[slots, :1], launch, target, config)  # the launch point reads it
        swap = swap & (jnp.abs(yaw) <= 1.0)
        action = jnp.where(swap[:, None], action.at[:, 1].set(yaw), action)
    return Relabelled(
        jnp.where(swap[:, None], new, features),
        action,
        jnp.where(swap, -miss, reward),
        jnp.where(swap[:, None], target, stored),
    )


def launch_of(action: jax.Array, launch: jax.Array, target: jax.Array, config: TrainConfig) -> Launch:
    """Launch states of policy actions in [-1, 1] (B, 3) from launch points at targets (B, 3): in
    the ``target`` frame the yaw is counted from the target's bearing (``config.action_frame``)."""
    bounds = config.task.bounds
    physical = task.world_action(action, launch, target, bounds, config.action_frame)
    if config.action_frame == "target":  # the world's yaw may lie anywhere the bearing turns it
        bounds = dataclasses.replace(bounds, yaw=(-180.0, 180.0))
    return launch_from_action(physical, launch, bounds)


def frame_yaw(trajectory: jax.Array, launch: jax.Array, target: jax.Array, config: TrainConfig) -> jax.Array:
    """(N,) the yaw action in [-1, 1], in ``config.action_frame``, that launched throws of
    trajectories (N, T >= 1, F) (its first point is the launch: the velocity's heading is the yaw) had
    they been aimed at ``target`` (N, 3) from ``launch``; beyond [-1, 1] where no action could."""
    yaw = jnp.rad2deg(launch_heading(trajectory))
    if config.action_frame == "target":
        yaw = yaw - task.bearing(launch, target)
    physical = jnp.stack([jnp.zeros_like(yaw), yaw, jnp.zeros_like(yaw)], axis=-1)  # pitch and speed unread
    return task.action_of(physical, config.task.bounds)[..., 1]


def fly(fleet: Fleet, design, action, launch, target, config: TrainConfig) -> Flight:
    """Throw designs ``design`` (B,) of ``fleet`` with policy actions in [-1, 1] (B, 3)."""
    return throw(fleet.take(design), launch_of(action, launch, target, config), target, config.flight)
