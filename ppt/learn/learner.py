"""The pure training program: one train state, one fused step, ``make_train(config, fleet)``.

A training step, all inside one ``jit``: encode each environment's previous throws with the
current VAE -> act -> throw ``envs`` planes in MJX -> store the throws -> G SAC gradient steps
(``lax.scan``; each samples transitions and encodes their histories with the current VAE) ->
VAE Adam steps on the newest k trajectories when due. Each stage is a module-level pure function
(``env_step``, ``sac_batch``, ``sac_updates``, ``vae_update_ids``, ``vae_updates``, ``evaluate``);
``make_train`` only binds them to a config and a fleet. The host loop (``ppt.train``) logs,
evaluates, checkpoints and draws, and ``jax.jit(jax.vmap(trainer.train))`` trains many seeds at once.

The two settings differ only in where the history comes from: ``onestep`` reads it from the
plane store (per design, the ids of its last n throws, kept across episodes); ``multistep``
keeps it per environment and empties it when an episode of ``history + 1`` throws begins.
All environments run their episodes in lockstep, so every step has one throw number.
Evaluation throws each plane n + 1 times from an empty history through the same replay and
history code as training, so what the agent sees at throw t is built the same way in both.

What the state tells of the plane follows ``config.identity``: per previous throw its VAE latent
or a summary (``throw_features``), or the design's parameters, which the replay stores beside
each state's task features (``state_task``), or those parameters as an estimator reads them from
the previous throws (``estimated_state``; it learns by regression on the stored parameters, one
Adam step per SAC step: ``estimator_update``, or on new throws of known planes simulated for it
each step: ``estimator_practice``), or nothing more.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from ppt.learn import estimator, residual, sac, task, vae
from ppt.learn import replay as rb
from ppt.learn.config import TrainConfig
from ppt.sim.model import Fleet
from ppt.sim.rotation import yaw_turn
from ppt.sim.throw import (
    TRAJECTORY_FEATURES,
    Flight,
    Launch,
    headed_points,
    launch_from_action,
    launch_heading,
    throw,
)

ACTION_DIM = 3
LATENT_CHUNK = 1024  # replay slots per encoder call of latent_table
MISS_DIM = 3  # a miss vector's numbers (``task.miss_vectors``)
SAC_METRICS = ("critic_loss", "actor_loss", "temperature", "entropy", "q", "temperature_loss")


@struct.dataclass
class Envs:
    """The parallel environments, (B, ...) each."""

    design: jax.Array  # (B,) int32 index into the training fleet
    history: jax.Array  # (B, n) int32 throw ids, oldest first (multistep; unused in onestep)
    launch: jax.Array  # (B, 3)
    target: jax.Array  # (B, 3)


@struct.dataclass
class TrainState:
    """Everything a run needs to continue exactly: a checkpoint is this pytree."""

    sac: sac.SACState
    vae: vae.VAEState
    replay: rb.Replay
    plane_store: jax.Array  # (D, n) int32: each design's last n throw ids (onestep)
    envs: Envs
    rng: jax.Array
    step: jax.Array  # () int32 training steps done
    vae_updates: jax.Array  # () int32
    estimator: Any = None  # estimator.EstimatorState with identity=estimate, else None


@struct.dataclass
class EvalTasks:
    """What an evaluation throws: E episodes of T = n + 1 throws, one design per episode."""

    design: jax.Array  # (E,) int32 index into the evaluated fleet
    launch: jax.Array  # (T, E, 3)
    target: jax.Array  # (T, E, 3)


class Trainer(NamedTuple):
    """Pure functions of one run, bound to its config and training fleet."""

    init: Callable  # rng -> TrainState
    chunk: Callable  # TrainState -> (TrainState, metrics (log_every,) each)
    evaluate: Callable  # (TrainState, Fleet, rng) -> rewards (episodes, throws)
    train: Callable  # rng -> (TrainState, metrics (steps,) each)


def throw_dim(config: TrainConfig) -> int:
    """Numbers per previous throw in the agent's state: a latent, a summary, or none."""
    return {"vae": config.vae.latent, "vae+estimate": config.vae.latent, "summary": task.SUMMARY_FEATURES}.get(
        config.identity, 0
    )


def reads_history(config: TrainConfig) -> bool:
    """Whether a state's numbers come from the throws it refers to (so a replay that overwrote one
    of them no longer holds that state)."""
    return config.history > 0 and (throw_dim(config) > 0 or config.estimates)


def stores_design(config: TrainConfig) -> bool:
    """Whether the replay keeps each state's design parameters: as the state (privileged) or as
    the estimator's regression target (estimate)."""
    return config.identity == "privileged" or config.estimates


def task_dim(config: TrainConfig) -> int:
    """Numbers per state that the replay stores: the task features and (``stores_design``) the design's parameters."""
    return task.design_slice(config.ranges).stop if stores_design(config) else task.TASK_FEATURES


def obs_dim(config: TrainConfig) -> int:
    """Numbers in the agent's state; where it ``estimates`` the estimate replaces the stored
    parameters and one number, the fraction of the history held, follows (then the latents of
    ``vae+estimate``)."""
    return task_dim(config) + config.estimates + config.history * throw_dim(config)


# --- the agent's view of previous throws ---------------------------------------------------------


def encode_available(vae_state: vae.VAEState, trajectory, mask, available, config: TrainConfig) -> jax.Array:
    """VAE means (..., latent) of trajectories (..., T, F); zero where ``available`` (...) is False."""
    shape = available.shape
    if available.size == 0:
        return jnp.zeros((*shape, config.vae.latent), jnp.float32)
    flat = lambda x: x.reshape(-1, *x.shape[len(shape) :])  # noqa: E731
    mu, _ = vae.encode(vae_state, flat(trajectory), flat(mask), config.vae)
    mu = jax.lax.stop_gradient(mu.reshape(*shape, -1))
    return jnp.where(available[..., None], mu, 0.0)


def throw_features(vae_state: vae.VAEState, trajectory, mask, available, config: TrainConfig) -> jax.Array:
    """(..., ``throw_dim``) what the state holds of each trajectory (..., T, F): its VAE mean or its
    summary, zero where ``available`` is False; nothing for the identities without a history."""
    if config.identity in ("vae", "vae+estimate"):
        return encode_available(vae_state, trajectory, mask, available, config)
    if config.identity == "summary":
        interval = config.flight.record_every(config.physics.timestep) * config.physics.timestep
        return jnp.where(available[..., None], task.throw_summary(trajectory, mask, interval), 0.0)
    return jnp.zeros((*available.shape, 0), jnp.float32)


def estimated_state(
    estimator_state: estimator.EstimatorState, features, trajectory, mask, available, config: TrainConfig
) -> jax.Array:
    """(N, ``obs_dim``) an ``identity=estimate`` state: the task features of ``features`` (N, task_dim),
    the design estimated from the n throws (N, n, T, F) of its history, held where ``available``
    (N, n), and the fraction held. The agent does not train the estimator: no gradient flows back.
    With ``vae+estimate`` the state's latents (``throw_features``) come after these."""
    guess = jax.lax.stop_gradient(estimator.estimate(estimator_state, trajectory, mask, available, config.estimator))
    held = jnp.sum(available.astype(jnp.float32), axis=-1, keepdims=True) / max(available.shape[-1], 1)  # n = 0: 0
    return jnp.concatenate([features[..., : task.TASK_FEATURES], guess, held], axis=-1)


def observe(vae_state, estimator_state, features, trajectory, mask, available, config: TrainConfig) -> jax.Array:
    """(N, ``obs_dim``) the agent's state from what the replay stores of it, ``features`` (N, task_dim),
    and the n throws (N, n, T, F) of its history (``rb.lookup``), as ``config.identity`` says."""
    latents = throw_features(vae_state, trajectory, mask, available, config)
    return state_of(estimator_state, features, trajectory, mask, available, latents, config)


def state_of(estimator_state, features, trajectory, mask, available, latents, config: TrainConfig) -> jax.Array:
    """(N, ``obs_dim``) a state from its stored ``features`` (N, task_dim), its history's throws
    (N, n, T, F) held where ``available`` (N, n), and their ``throw_features`` ``latents`` (N, n, D),
    however these were computed (encoded, or read from ``latent_table``)."""
    if config.estimates:
        features = estimated_state(estimator_state, features, trajectory, mask, available, config)
    return task.observation(features, latents)


def state_task(fleet: Fleet, design: jax.Array, launch: jax.Array, target: jax.Array, config: TrainConfig):
    """(B, ``task_dim``) what a state holds besides its history: the task features of each launch and
    target (B, 3) in ``config.action_frame``, and (``stores_design``) the parameters of designs
    ``design`` (B,) of ``fleet``."""
    features = task.task_features(launch, target, config.action_frame)
    if not stores_design(config):
        return features
    return jnp.concatenate([features, task.design_parameters(fleet.vertices[design], config.ranges)], axis=-1)


def store_positions(onehot: jax.Array, design: jax.Array, n: int) -> jax.Array:
    """(B,) each throw's slot in its design's row of an n-slot plane store after its batch: n - 1
    for the design's last throw of the batch, n - 2 for the one before, and n (out of range: not
    stored) for those older than its newest n. Never two kept throws of a design in one slot, so the
    store's scatter does not depend on the order a device applies it in. ``onehot`` (B, D) is
    ``design`` (B,) one-hot."""
    after = jnp.flip(jnp.cumsum(jnp.flip(onehot, 0), 0), 0) - onehot  # same-design throws later in the batch
    later = jnp.take_along_axis(after, design[:, None], 1)[:, 0]
    return jnp.where(later < n, n - 1 - later, n)


def push_store(store: jax.Array, design: jax.Array, ids: jax.Array) -> jax.Array:
    """The plane store (D, n) after throws ``ids`` (B,) of designs ``design`` (B,), in env order."""
    D, n = store.shape
    if n == 0:
        return store
    onehot = (design[:, None] == jnp.arange(D)[None]).astype(jnp.int32)  # (B, D)
    shift = jnp.minimum(onehot.sum(0), n)  # (D,)
    src = jnp.arange(n)[None] + shift[:, None]
    kept = jnp.take_along_axis(store, jnp.minimum(src, n - 1), 1)  # slots from beyond n: overwritten below
    return kept.at[design, store_positions(onehot, design, n)].set(ids, mode="drop")


def acting_history(state: TrainState, config: TrainConfig) -> jax.Array:
    """(B, n) ids of the throws each environment's agent sees now."""
    return state.plane_store[state.envs.design] if config.setting == "onestep" else state.envs.history


def transition_histories(history: jax.Array, ids: jax.Array, setting: str) -> tuple[jax.Array, jax.Array]:
    """The throw ids behind a stored transition's state and next state, (N, n) each.

    history: (N, n) the ids the agent saw when it threw ``ids`` (N,). A multistep next state sees
    this throw's history shifted by one with the throw itself last; a one-step transition is
    terminal, so its next state is never bootstrapped and reuses the state's history.
    """
    if setting == "onestep":
        return history, history
    return history, rb.shift_in(history, ids)


def fresh_weight(history: jax.Array, available: jax.Array) -> jax.Array:
    """(N,) 1 where every throw a state refers to is still held, 0 where the replay overwrote one.

    history: (N, n) ids (MISSING where the agent saw no throw); available: (N, n) from ``rb.lookup``.
    """
    return jnp.all(available | (history == rb.MISSING), axis=-1).astype(jnp.float32)


def latent_table(vae_state: vae.VAEState, replay: rb.Replay, config: TrainConfig) -> jax.Array:
    """(C, latent) the current VAE's mean of every replay slot, encoded ``LATENT_CHUNK`` slots at a
    time and only as far as the replay is filled (later rows are zero; no held throw lives there).

    Within a training step the VAE is fixed, so one table serves all G gradient steps: each held
    throw is encoded once instead of once per transition that refers to it (up to G x batch x
    (n + 1) encodings). The loop's trip count follows the fill, so early steps are cheap.
    """
    C = replay.capacity
    chunk = min(C, LATENT_CHUNK)
    chunks = (jnp.minimum(replay.count, C) + chunk - 1) // chunk

    def one(i, table):
        start = jnp.minimum(i * chunk, C - chunk)  # the last chunk overlaps the one before: same values
        take = lambda x: jax.lax.dynamic_slice_in_dim(x, start, chunk)  # noqa: E731
        mu, _ = vae.encode(vae_state, take(replay.trajectory), take(replay.mask), config.vae)
        return jax.lax.dynamic_update_slice_in_dim(table, mu.astype(table.dtype), start, 0)

    table = jax.lax.fori_loop(0, chunks, one, jnp.zeros((C, config.vae.latent), jnp.float32))
    return jax.lax.stop_gradient(table)


def uses_latent_table(config: TrainConfig) -> bool:
    """Whether a step's gradient steps read ``latent_table`` (encoding at most the replay's
    capacity) rather than encode each sampled history (G x batch x throws per transition)."""
    per_transition = config.history + (config.setting == "multistep")
    return (
        trains_vae(config) and config.replay_capacity <= config.gradient_steps * config.sac.batch_size * per_transition
    )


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


def sac_batch(
    vae_state: vae.VAEState,
    replay: rb.Replay,
    ids: jax.Array,
    config: TrainConfig,
    table: jax.Array | None = None,
    rng: jax.Array | None = None,
    estimator_state: estimator.EstimatorState | None = None,
) -> sac.Transitions:
    """Transitions of throws ``ids`` (N,), their histories encoded with the current VAE (or read
    from that VAE's ``latent_table``: the same numbers), or summarized, or read by the current
    estimator (``estimated_state``), as ``config.identity`` says.
    A state that does not read its throws (``reads_history``) is never stale: weight 1. With ``rng`` and
    ``config.relabel`` > 0, part of the batch is aimed at new targets (``relabel``). Rewards are
    minus the miss in metres (``task.reward``, a relabelled one's ``task.path_distance``)."""
    n = config.history
    slots = ids % replay.capacity
    history = replay.history[slots]
    obs_ids, next_ids = transition_histories(history, ids, config.setting)
    # One encoder call for both states: multistep's next state shares n - 1 throws with the state.
    wanted = obs_ids if config.setting == "onestep" else jnp.concatenate([obs_ids, next_ids[:, -1:]], axis=1)
    trajectory, mask, available = rb.lookup(replay, wanted)
    if table is None:
        z = throw_features(vae_state, trajectory, mask, available, config)
    else:
        z = jnp.where(available[..., None], table[rb.slots_of(replay, wanted)], 0.0)

    def state(stored, part):  # the throws of columns ``part`` of ``wanted``
        return state_of(
            estimator_state, stored, trajectory[:, part], mask[:, part], available[:, part], z[:, part], config
        )

    features, action, reward, target = relabel(replay, slots, rng, config)
    obs = state(features, slice(0, n))
    next_obs = obs if config.setting == "onestep" else state(replay.next_task[slots], slice(1, None))
    outcome = None
    if config.critic == "miss":
        points, mask = replay.trajectory[slots, :, :3], replay.mask[slots]
        outcome = task.miss_vectors(points, mask, stored_launches(features), target, config.action_frame)
    return sac.Transitions(
        obs=obs, action=action, next_obs=next_obs,
        reward=reward,
        done=replay.done[slots],
        weight=fresh_weight(history, available[:, :n]) if reads_history(config) else jnp.ones(ids.shape, jnp.float32),
        outcome=outcome,
    )  # fmt: skip


def critic_value(config: TrainConfig) -> Callable[[jax.Array], jax.Array] | None:
    """With ``critic=miss``, Q of a predicted miss vector (..., 3) (``task.miss_vectors``): what the
    learner maximizes for a throw that misses by its miss vector's length (the reward: minus that
    length); None where the critics predict Q."""
    if config.critic != "miss":
        return None

    def value(miss: jax.Array) -> jax.Array:
        length = jnp.sqrt(jnp.maximum(jnp.sum(miss**2, axis=-1), 1e-12))  # finite gradients at a hit
        return -length

    return value


# --- updates -------------------------------------------------------------------------------------


def _nan_metrics(keys) -> dict:
    return {k: jnp.full((), jnp.nan, jnp.float32) for k in keys}


def estimator_update(
    estimator_state: estimator.EstimatorState, replay: rb.Replay, ids: jax.Array, config: TrainConfig
) -> tuple[estimator.EstimatorState, jax.Array]:
    """One Adam step of the estimator on the histories behind throws ``ids`` (N,), each against its
    design's stored parameters; a history the replay overwrote in part weighs 0. Returns the loss too."""
    slots = ids % replay.capacity
    history = replay.history[slots]
    trajectory, mask, available = rb.lookup(replay, history)
    target = replay.task[slots, task.TASK_FEATURES :]
    weight = fresh_weight(history, available)
    new, m = estimator.update(estimator_state, trajectory, mask, available, target, weight, config.estimator)
    return new, m["loss"]


def practices_estimator(config: TrainConfig) -> bool:
    """Whether the estimator learns from throws simulated for it (``estimator_practice``) rather
    than from the SAC batches' stored histories (``estimator_update``)."""
    return config.estimates and config.estimator.source != "replay"


@struct.dataclass
class PracticeBank:
    """Throws of known planes simulated once with random launches (``estimator.source=bank``): the
    estimator's practice and, with ``bank_share``, part of every SAC batch (``bank_transitions``)."""

    trajectory: jax.Array  # (P, K, T, F) K throws of each of P planes
    mask: jax.Array  # (P, K, T)
    action: jax.Array  # (P, K, 3) the actions in [-1, 1] that launched them (their yaw's frame aside)
    target: jax.Array  # (P, Q) the planes' ``task.design_parameters``

    @property
    def num_designs(self) -> int:
        return int(self.target.shape[0])


def bank_histories(bank: PracticeBank, rng: jax.Array, histories: int, n: int) -> PracticeBank:
    """H random planes of ``bank``, as a bank of H planes of n throws each (trajectories
    (H, n, T, F), masks, actions, targets (H, Q)): n of the plane's K throws without repeats, in a
    random order."""
    d_rng, o_rng = jax.random.split(rng)
    design = jax.random.randint(d_rng, (histories,), 0, bank.num_designs)
    order = jnp.argsort(jax.random.uniform(o_rng, (histories, bank.trajectory.shape[1])), axis=1)[:, :n]

    def pick(x):  # the n throws alone, not the plane's K
        return x[design[:, None], order]

    return PracticeBank(pick(bank.trajectory), pick(bank.mask), pick(bank.action), bank.target[design])


def bank_transitions(
    bank: PracticeBank,
    estimator_state: estimator.EstimatorState,
    rng: jax.Array,
    count: int,
    config: TrainConfig,
    vae_state: vae.VAEState | None = None,
) -> sac.Transitions:
    """``count`` one-step transitions of the bank's random launches, for the critics to learn the
    launches the policy never tries (``bank_share``). Each is a throw of a random plane of the bank
    aimed at a target of the task's distribution, its yaw action uniform in [-1, 1] and its path
    turned to that yaw's heading (a flight turned about the vertical through its launch flies the
    same path turned: ``ppt.learn.residual``), scored as ``relabel`` scores a stored throw. Its
    state reads k of n other throws of the plane, k uniform in 0..n, held in the history's last k
    slots as the replay's histories fill (``held_prefix`` reversed), as the estimator practises."""
    n = config.history
    d_rng, t_rng, y_rng, h_rng = jax.random.split(rng, 4)
    picked = bank_histories(bank, d_rng, count, n + 1)
    trajectory, mask = picked.trajectory[:, 0], picked.mask[:, 0]
    launch = trajectory[:, 0, :3]  # above the origin, where every throw starts
    target = task.sample_targets(t_rng, count, config.task)
    yaw = jax.random.uniform(y_rng, (count,), minval=-1.0, maxval=1.0)
    action = picked.action[:, 0].at[:, 1].set(yaw)
    heading = jnp.deg2rad(task.world_action(action, launch, target, config.task.bounds, config.action_frame)[:, 1])
    points = headed_points(trajectory, heading)
    features = task.task_features(launch, target, config.action_frame)
    held = held_prefix(h_rng, count, n)[:, ::-1]
    obs = observe(vae_state, estimator_state, features, picked.trajectory[:, 1:], picked.mask[:, 1:], held, config)
    outcome = None
    if config.critic == "miss":
        outcome = task.miss_vectors(points, mask, launch, target, config.action_frame)
    reward = -task.path_distance(points, mask, target)
    return sac.Transitions(
        obs=obs, action=action, next_obs=obs,
        reward=reward,
        done=jnp.ones((count,), bool), weight=jnp.ones((count,), jnp.float32), outcome=outcome,
    )  # fmt: skip


def replayed_actions(replay: rb.Replay, rng: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """(*shape, 3) actions drawn from those the replay holds, so simulated throws follow the
    agent's own launches; uniform random ones while it holds none."""
    a_rng, u_rng = jax.random.split(rng)
    held = jnp.minimum(replay.count, replay.capacity)
    stored = replay.action[jax.random.randint(a_rng, shape, 0, jnp.maximum(held, 1))]
    uniform = jax.random.uniform(u_rng, (*shape, ACTION_DIM), minval=-1.0, maxval=1.0)
    return jnp.where(held > 0, stored, uniform)


def estimator_practice(
    estimator_state: estimator.EstimatorState,
    practice: Fleet | PracticeBank,
    replay: rb.Replay | None,
    rng: jax.Array,
    updates: int,
    config: TrainConfig,
) -> tuple[estimator.EstimatorState, jax.Array]:
    """``updates`` Adam steps of the estimator, each on ``estimator.histories`` histories of known
    planes, the first k of their n throws held, k uniform in 0..n (``held_prefix``): of random
    designs of the fleet ``practice`` thrown afresh with actions the replay holds
    (``replayed_actions``), so that no history comes twice and each step's loss is its error on
    histories it never saw; or drawn from the bank ``practice`` (``bank_histories``; ``replay``
    unused). Returns the mean loss too."""
    H, n = config.estimator.histories, config.history

    def one(reader, key):
        d_rng, a_rng, h_rng, s_rng = jax.random.split(key, 4)
        if isinstance(practice, PracticeBank):
            picked = bank_histories(practice, d_rng, H, n)
            trajectory, mask, target = picked.trajectory, picked.mask, picked.target
        else:
            design = jax.random.randint(d_rng, (H,), 0, practice.num_designs)
            action = replayed_actions(replay, a_rng, (H, n))
            trajectory, mask = simulated_histories(practice, design, action, s_rng, config)
            target = task.design_parameters(practice.vertices[design], config.ranges)
        reader, m = estimator.update(
            reader, trajectory, mask, held_prefix(h_rng, H, n), target, jnp.ones(H, jnp.float32), config.estimator
        )
        return reader, m["loss"]

    reader, losses = jax.lax.scan(one, estimator_state, jax.random.split(rng, updates))
    return reader, jnp.mean(losses)


def update_metrics(config: TrainConfig) -> tuple[str, ...]:
    """What ``sac_updates`` reports: SAC's metrics, and the estimator's loss where it learns there."""
    return SAC_METRICS + (("estimator_loss",) if config.estimates and not practices_estimator(config) else ())


def bank_rows(config: TrainConfig) -> int:
    """How many of each SAC batch's rows are the bank's random launches (``bank_share``): never
    all of them."""
    return min(round(config.bank_share * config.sac.batch_size), config.sac.batch_size - 1)


def sac_updates(
    state: TrainState, rng: jax.Array, config: TrainConfig, practice: Fleet | PracticeBank | None = None
) -> tuple[TrainState, dict]:
    """The state after G SAC gradient steps on uniform replay samples, once ``learning_starts``
    throws are held; their histories' latents come from one ``latent_table`` where that encodes
    less. With ``identity=estimate`` each step's batch also gives the estimator an Adam step
    (``estimator_update``), after the agent's states were read with the estimator before it.
    With ``bank_share``, ``bank_rows`` of each batch are transitions of the bank ``practice``
    (``bank_transitions``) in place of replay samples.

    Metrics (``update_metrics``) are the means over the G steps, NaN when no step ran.
    """
    banked = bank_rows(config)
    if banked and not isinstance(practice, PracticeBank):
        raise ValueError("bank_share draws SAC rows from the estimator's bank: pass it as practice")

    def run(learners):
        table = latent_table(state.vae, state.replay, config) if uses_latent_table(config) else None

        def one(learners, key):
            agent, reader = learners
            s_rng, u_rng = jax.random.split(key)
            ids = rb.sample(state.replay, s_rng, config.sac.batch_size - banked)
            # folded, not split: without relabelling every other draw stays what it was
            batch = sac_batch(state.vae, state.replay, ids, config, table, jax.random.fold_in(key, 2), reader)
            if banked:
                extra = bank_transitions(practice, reader, jax.random.fold_in(key, 3), banked, config, state.vae)
                batch = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), batch, extra)
            agent, m = sac.update(agent, batch, u_rng, config.sac, critic_value(config))
            if reader is not None and not practices_estimator(config):
                reader, m["estimator_loss"] = estimator_update(reader, state.replay, ids, config)
            return (agent, reader), m

        learners, m = jax.lax.scan(one, learners, jax.random.split(rng, config.gradient_steps))
        return learners, jax.tree.map(jnp.mean, m)

    def skip(learners):
        return learners, _nan_metrics(update_metrics(config))

    learners = (state.sac, state.estimator)
    if config.gradient_steps:
        learners, metrics = jax.lax.cond(state.replay.count >= config.learning_starts, run, skip, learners)
    else:
        learners, metrics = skip(learners)
    return state.replace(sac=learners[0], estimator=learners[1]), metrics


def vae_update_ids(count: jax.Array, envs: int, every: int) -> tuple[jax.Array, jax.Array]:
    """Which throws the VAE learns from after a step that brought the replay to ``count`` throws.

    The VAE takes one Adam step per run of ``every`` consecutive throws, on each run completed by
    the step's ``envs`` throws: envs // every runs when every divides envs, else (every a multiple
    of envs) one run on the steps where count is a multiple of every.
    Returns (due () bool, ids (runs, every) int32).
    """
    runs = max(1, envs // every)
    due = jnp.asarray(True) if every <= envs else (count % every == 0)
    ids = count - (runs - jnp.arange(runs)[:, None]) * every + jnp.arange(every)[None]
    return due, ids.astype(jnp.int32)


def trains_vae(config: TrainConfig) -> bool:
    """Whether the agent's states read the VAE (``identity=vae`` or ``vae+estimate``, with a history). When they do not,
    the VAE is never updated: under ``vmap`` its ``cond`` would run the update every step for nothing."""
    return config.identity in ("vae", "vae+estimate") and config.history > 0


def vae_updates(state: TrainState, rng: jax.Array, config: TrainConfig) -> tuple[vae.VAEState, jax.Array, dict]:
    """The VAE after this step's due Adam steps, the updated step counter, and the mean loss (NaN
    when none was due, and always where ``trains_vae`` is False)."""
    if not trains_vae(config):
        return state.vae, state.vae_updates, {"vae_loss": jnp.full((), jnp.nan, jnp.float32)}
    due, ids = vae_update_ids(state.replay.count, config.envs, config.vae_update_every)

    def one(v, run):
        j, run_ids = run
        trajectory, mask, _ = rb.lookup(state.replay, run_ids)
        v, m = vae.update(v, trajectory, mask, jax.random.fold_in(rng, j), config.vae)
        return v, m["loss"]

    def run(v):
        v, losses = jax.lax.scan(one, v, (jnp.arange(ids.shape[0]), ids))
        return v, jnp.mean(losses)

    v, loss = jax.lax.cond(due, run, lambda v: (v, jnp.full((), jnp.nan, jnp.float32)), state.vae)
    return v, state.vae_updates + jnp.where(due, ids.shape[0], 0), {"vae_loss": loss}


# --- environments --------------------------------------------------------------------------------


def episode_designs(rng: jax.Array, episode: jax.Array, config: TrainConfig) -> jax.Array:
    """(B,) training designs of the ``episode``-th round of episodes: random ones from the store,
    or (``design_draw=fresh``) the next B of the pool in turn."""
    B = config.envs
    if config.design_draw == "fresh":
        return ((episode * B + jnp.arange(B)) % config.designs).astype(jnp.int32)
    return jax.random.randint(rng, (B,), 0, config.designs)


def new_envs(rng: jax.Array, config: TrainConfig, episode: jax.Array | int = 0) -> Envs:
    """Environments at the start of round ``episode``: its designs, empty histories, new tasks."""
    d_rng, l_rng, t_rng = jax.random.split(rng, 3)
    B = config.envs
    return Envs(
        design=episode_designs(d_rng, jnp.asarray(episode), config),
        history=jnp.full((B, config.history), rb.MISSING, jnp.int32),
        launch=task.sample_launches(l_rng, B, config.task),
        target=task.sample_targets(t_rng, B, config.task),
    )


def advance_envs(envs: Envs, ids: jax.Array, done: jax.Array, fresh: Envs) -> Envs:
    """The environments after throws ``ids`` (B,): a new task each throw; at an episode's end
    (``done``, scalar) a new design and an empty history from ``fresh``, else the throw joins the history."""
    return Envs(
        design=jnp.where(done, fresh.design, envs.design),
        history=jnp.where(done, fresh.history, rb.shift_in(envs.history, ids)),
        launch=fresh.launch,
        target=fresh.target,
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
    low, high = config.task.bounds.yaw
    return 2.0 * (yaw - low) / (high - low) - 1.0


def fly(fleet: Fleet, design, action, launch, target, config: TrainConfig) -> Flight:
    """Throw designs ``design`` (B,) of ``fleet`` with policy actions in [-1, 1] (B, 3)."""
    return throw(fleet.take(design), launch_of(action, launch, target, config), target, config.flight)


def simulated_histories(
    fleet: Fleet, design: jax.Array, action: jax.Array, rng: jax.Array, config: TrainConfig
) -> tuple[jax.Array, jax.Array]:
    """Trajectories (N, n, T, F) and masks (N, n, T) of n throws of each design ``design`` (N,) of
    ``fleet`` with actions (N, n, 3), from launch heights of the task's distribution: histories of
    known planes, as many as wanted, for the estimator (the targets drawn do not change a flight)."""
    N, n = action.shape[:2]
    l_rng, t_rng = jax.random.split(rng)
    launch = task.sample_launches(l_rng, N * n, config.task)
    target = task.sample_targets(t_rng, N * n, config.task)
    flight = fly(fleet, jnp.repeat(design, n), action.reshape(N * n, ACTION_DIM), launch, target, config)
    return flight.trajectory.reshape(N, n, *flight.trajectory.shape[1:]), flight.mask.reshape(N, n, -1)


def held_prefix(rng: jax.Array, histories: int, n: int) -> jax.Array:
    """(histories, n) masks of the first k throws held, k uniform in 0..n: the states of every
    throw of an episode, from no history to a full one."""
    k = jax.random.randint(rng, (histories, 1), 0, n + 1)
    return jnp.arange(n)[None] < k


def env_step(state: TrainState, fleet: Fleet, rng: jax.Array, config: TrainConfig) -> tuple[TrainState, dict]:
    """Act in every environment, throw, store the throws; the agent and the VAE are not updated."""
    act_rng, random_rng, env_rng = jax.random.split(rng, 3)
    envs, B = state.envs, config.envs
    throw_number = state.step % config.episode_throws
    history = acting_history(state, config)
    features = task.task_features(envs.launch, envs.target)
    state_features = state_task(fleet, envs.design, envs.launch, envs.target, config)
    obs = observe(state.vae, state.estimator, state_features, *rb.lookup(state.replay, history), config)
    random = jax.random.uniform(random_rng, (B, ACTION_DIM), minval=-1.0, maxval=1.0)
    policy = sac.act(state.sac, obs, act_rng, config.sac)
    action = jnp.where(state.replay.count >= config.learning_starts, policy, random)
    flight = fly(fleet, envs.design, action, envs.launch, envs.target, config)
    reward = task.reward(flight, features)

    done = throw_number == config.episode_throws - 1
    fresh = new_envs(env_rng, config, (state.step + 1) // config.episode_throws)
    next_design = jnp.where(done, fresh.design, envs.design)  # as advance_envs draws it
    next_features = state_task(fleet, next_design, fresh.launch, fresh.target, config)
    replay, ids = rb.add(
        state.replay, state_features, next_features, action, reward, jnp.broadcast_to(done, (B,)),
        history, flight.trajectory, flight.mask,
    )  # fmt: skip
    store = push_store(state.plane_store, envs.design, ids) if config.setting == "onestep" else state.plane_store
    state = state.replace(
        replay=replay, plane_store=store, envs=advance_envs(envs, ids, done, fresh), step=state.step + 1
    )
    metrics = {
        "reward": jnp.mean(reward),
        "miss": jnp.mean(-reward),
        "throw_number": throw_number + 1,
        "diverged": jnp.mean(flight.diverged.astype(jnp.float32)),
        "landed": jnp.mean(flight.landed.astype(jnp.float32)),
        "history_filled": jnp.mean(jnp.sum(history >= 0, axis=-1)) if config.history else jnp.zeros(()),
    }
    return state, metrics


def train_step(
    state: TrainState, fleet: Fleet, config: TrainConfig, practice: Fleet | PracticeBank
) -> tuple[TrainState, dict]:
    """One fused training step: throw and store, then SAC and VAE updates on the new replay; where
    the estimator practises (``practices_estimator``) it does so on ``practice`` first."""
    rng, env_rng, sac_rng, vae_rng = jax.random.split(state.rng, 4)
    state, metrics = env_step(state.replace(rng=rng), fleet, env_rng, config)
    if practices_estimator(config):  # before SAC, which reads its states with the estimator
        key = jax.random.fold_in(sac_rng, 1)
        reader, metrics["estimator_loss"] = estimator_practice(
            state.estimator, practice, state.replay, key, config.estimator.updates, config
        )
        state = state.replace(estimator=reader)
    state, sac_metrics = sac_updates(state, sac_rng, config, practice)
    vae_state, vae_count, vae_metrics = vae_updates(state, vae_rng, config)
    state = state.replace(vae=vae_state, vae_updates=vae_count)
    return state, {**metrics, **sac_metrics, **vae_metrics}


def new_replay(capacity: int, config: TrainConfig) -> rb.Replay:
    """An empty replay of ``capacity`` throws, its states ``task_dim`` wide."""
    points = config.flight.record_points
    return rb.init(capacity, config.history, ACTION_DIM, points, TRAJECTORY_FEATURES, task_dim(config))


def init_state(
    rng: jax.Array,
    fleet: Fleet,
    config: TrainConfig,
    vae_init: vae.VAEState | None = None,
    *,
    practice: Fleet | PracticeBank,
) -> TrainState:
    """A fresh run. Without ``vae_init`` the VAE starts fresh, its normalization fitted to a first
    batch of random throws of the training designs; so is the estimator's (``identity=estimate``),
    which then takes ``estimator.pretrain`` practice steps on ``practice``."""
    sac_rng, vae_rng, env_rng, probe_rng, action_rng, state_rng = jax.random.split(rng, 6)
    estimates = config.estimates
    if vae_init is None or estimates:
        probe = new_envs(probe_rng, config)
        action = jax.random.uniform(action_rng, (config.envs, ACTION_DIM), minval=-1.0, maxval=1.0)
        flight = fly(fleet, probe.design, action, probe.launch, probe.target, config)
    vae_state = vae.init(vae_rng, flight.trajectory, flight.mask, config.vae) if vae_init is None else vae_init
    reader = None
    if estimates:
        design = task_dim(config) - task.TASK_FEATURES
        reader = estimator.init(jax.random.fold_in(rng, 1), flight.trajectory, flight.mask, design, config.estimator)
    n = config.history
    replay = new_replay(config.replay_capacity, config)
    if estimates and config.estimator.pretrain:  # the empty replay: random actions
        key = jax.random.fold_in(rng, 2)
        reader, _ = estimator_practice(reader, practice, replay, key, config.estimator.pretrain, config)
    return TrainState(
        sac=sac.init(sac_rng, obs_dim(config), ACTION_DIM, config.sac, MISS_DIM if config.critic == "miss" else None),
        vae=vae_state,
        replay=replay,
        plane_store=jnp.full((config.designs, n), rb.MISSING, jnp.int32),
        envs=new_envs(env_rng, config),
        rng=state_rng,
        step=jnp.zeros((), jnp.int32),
        vae_updates=jnp.zeros((), jnp.int32),
        estimator=reader,
    )


# --- evaluation ----------------------------------------------------------------------------------


def evaluation_tasks(config: TrainConfig, num_designs: int, rng: jax.Array) -> EvalTasks:
    """The episodes an evaluation throws: ``eval_episodes`` over the designs in turn, each of
    ``history + 1`` throws at fresh targets. A fleet of more than ``eval_designs`` designs (a large
    training pool) is evaluated on its first ``eval_designs``. Deterministic in ``rng``; the
    best-launch search (``ppt.oracle``) scores exactly these."""
    count = min(num_designs, config.eval_designs)
    design = jnp.tile(jnp.arange(count, dtype=jnp.int32), config.eval_episodes // count)
    E = design.shape[0]

    def draw(key):
        l_rng, t_rng = jax.random.split(key)
        return task.sample_launches(l_rng, E, config.task), task.sample_targets(t_rng, E, config.task)

    launch, target = jax.vmap(draw)(jax.random.split(rng, config.history + 1))
    return EvalTasks(design=design, launch=launch, target=target)


def evaluation_flights(
    state: TrainState, fleet: Fleet, tasks: EvalTasks, config: TrainConfig
) -> tuple[jax.Array, Flight, jax.Array]:
    """The deterministic policy's rewards (T, E), flights (T, E, ...) and the states it acted on
    (T, E, ``obs_dim``) on ``tasks``, its actions refined on the miss critic where
    ``config.refine_steps`` says so (and corrected by the episode's previous throws where
    ``config.residual_width`` does), on states whose plane is first fitted to those throws where
    ``config.fit_steps`` says so; the history of each episode starts empty and fills throw by
    throw, through a replay of its own."""
    E, throws, n = tasks.design.shape[0], config.history + 1, config.history
    replay = new_replay(E * throws, config)
    history = jnp.full((E, n), rb.MISSING, jnp.int32)

    def one_throw(carry, launch_target):
        replay, history = carry
        launch, target = launch_target
        features = task.task_features(launch, target)
        state_features = state_task(fleet, tasks.design, launch, target, config)
        previous = residual.previous_throws(replay, history)
        obs = observe(state.vae, state.estimator, state_features, *previous[:3], config)
        action = sac.act(state.sac, obs, None, config.sac)
        if config.fit_steps:
            obs = residual.fitted_states(state.sac, obs, previous, launch, target, action, config)
            action = sac.act(state.sac, obs, None, config.sac)
        if config.refine_steps:
            correct = (
                residual.correction(state.sac, obs, previous, launch, target, config) if config.residual_width else None
            )
            action = sac.refine_to_zero_outcome(
                state.sac, obs, action, config.sac, config.refine_steps, correction=correct
            )
        flight = fly(fleet, tasks.design, action, launch, target, config)
        reward = task.reward(flight, features)
        done = jnp.zeros(E, bool)
        replay, ids = rb.add(
            replay, state_features, state_features, action, reward, done, history, flight.trajectory, flight.mask
        )
        return (replay, rb.shift_in(history, ids)), (reward, flight, obs)

    return jax.lax.scan(one_throw, (replay, history), (tasks.launch, tasks.target))[1]


def evaluate(state: TrainState, fleet: Fleet, rng: jax.Array, config: TrainConfig) -> jax.Array:
    """Deterministic-policy rewards (E, n + 1) on the episodes of ``evaluation_tasks``."""
    rewards, _, _ = evaluation_flights(state, fleet, evaluation_tasks(config, fleet.num_designs, rng), config)
    return rewards.T


def evaluate_estimates(
    state: TrainState, fleet: Fleet, rng: jax.Array, config: TrainConfig
) -> tuple[jax.Array, jax.Array]:
    """``evaluate``'s rewards (E, n + 1) and, from the same flights, the squared error per parameter
    of the design estimate in each throw's state against the design (E, n + 1), with
    ``identity=estimate``. On unseen planes against training planes, it says whether the
    estimator learned to tell planes or to recognize its own."""
    if not config.estimates:
        raise ValueError(f"identity={config.identity} holds no estimate of the design")
    tasks = evaluation_tasks(config, fleet.num_designs, rng)
    rewards, _, obs = evaluation_flights(state, fleet, tasks, config)
    true = task.design_parameters(fleet.vertices[tasks.design], config.ranges)  # (E, P)
    guess = obs[..., task.design_slice(config.ranges)]  # (T, E, P)
    return rewards.T, jnp.mean((guess - true) ** 2, axis=-1).T


# --- assembly ------------------------------------------------------------------------------------


def run_chunk(
    state: TrainState, fleet: Fleet, config: TrainConfig, practice: Fleet | PracticeBank
) -> tuple[TrainState, dict]:
    """``log_every`` training steps; metrics (log_every,) each."""
    return jax.lax.scan(lambda s, _: train_step(s, fleet, config, practice), state, None, length=config.log_every)


def make_train(
    config: TrainConfig,
    fleet: Fleet,
    vae_init: vae.VAEState | None = None,
    practice: Fleet | PracticeBank | None = None,
) -> Trainer:
    """The pure training functions of ``config`` on the training designs ``fleet``.

    vae_init: a pretrained VAE; without one the VAE starts fresh (see ``init_state``).
    practice: what the estimator practises on (``ppt.host.practice_source``): the ``estimator.designs``
      planes of its own, or (``estimator.source=bank``) a bank of throws of them or of the training
      planes; None where it practises on ``fleet`` or not at all.
    """
    if fleet.num_designs != config.designs:
        raise ValueError(f"the fleet has {fleet.num_designs} designs, the config {config.designs}")
    estimates, banked = config.estimates, config.estimator.source == "bank"
    wanted = (config.estimator.designs or (config.designs if banked else 0)) if estimates else 0
    have = practice.num_designs if practice is not None else 0
    if have != wanted or (wanted and isinstance(practice, PracticeBank) != banked):
        kind = "bank" if isinstance(practice, PracticeBank) else "fleet"
        got = "none" if practice is None else f"a {kind} of {have} planes"
        want = f"a {'bank' if banked else 'fleet'} of {wanted}" if wanted else "none"
        raise ValueError(f"practice: got {got}, estimator.source and estimator.designs ask for {want}")
    practice = fleet if practice is None else practice  # where it practises on the training planes
    init = functools.partial(init_state, fleet=fleet, config=config, vae_init=vae_init, practice=practice)
    chunk = functools.partial(run_chunk, fleet=fleet, config=config, practice=practice)

    def train(rng) -> tuple[TrainState, dict]:
        state, metrics = jax.lax.scan(lambda s, _: chunk(s), init(rng), None, length=config.chunks)
        return state, jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), metrics)

    return Trainer(init=init, chunk=chunk, evaluate=functools.partial(evaluate, config=config), train=train)
