"""One training step's stages: act, throw and store in every environment (``env_step``), then G SAC
gradient steps on replay samples (``sac_batch``, ``sac_updates``) and the VAE's due Adam steps on
the newest throws (``vae_update_ids``, ``vae_updates``), each a pure function of the ``TrainState``.

The two settings differ only in where the history comes from: ``onestep`` reads it from the
plane store (per design, the ids of its last n throws, kept across episodes); ``multistep``
keeps it per environment and empties it when an episode of ``history + 1`` throws begins.
All environments run their episodes in lockstep, so every step has one throw number.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ppt.learn import bank, estimator, observation, relabel, sac, task, vae
from ppt.learn import replay as rb
from ppt.learn.config import TrainConfig
from ppt.sim.model import Fleet
from ppt.sim.throw import TRAJECTORY_FEATURES

LATENT_CHUNK = 1024  # replay slots per encoder call of latent_table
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


def fresh_weight(history: jax.Array, available: jax.Array) -> jax.Array:
    """(N,) 1 where every throw a state refers to is still held, 0 where the replay overwrote one.

    history: (N, n) ids (MISSING where the agent saw no throw); available: (N, n) from ``rb.lookup``.
    """
    return jnp.all(available | (history == rb.MISSING), axis=-1).astype(jnp.float32)


def transition_histories(history: jax.Array, ids: jax.Array, setting: str) -> tuple[jax.Array, jax.Array]:
    """The throw ids behind a stored transition's state and next state, (N, n) each.

    history: (N, n) the ids the agent saw when it threw ``ids`` (N,). A multistep next state sees
    this throw's history shifted by one with the throw itself last; a one-step transition is
    terminal, so its next state is never bootstrapped and reuses the state's history.
    """
    if setting == "onestep":
        return history, history
    return history, rb.shift_in(history, ids)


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
        z = observation.throw_features(vae_state, trajectory, mask, available, config)
    else:
        z = jnp.where(available[..., None], table[rb.slots_of(replay, wanted)], 0.0)

    def state(stored, part):  # the throws of columns ``part`` of ``wanted``
        return observation.state_of(
            estimator_state, stored, trajectory[:, part], mask[:, part], available[:, part], z[:, part], config
        )

    features, action, reward, target = relabel.relabel(replay, slots, rng, config)
    obs = state(features, slice(0, n))
    next_obs = obs if config.setting == "onestep" else state(replay.next_task[slots], slice(1, None))
    outcome = None
    if config.critic == "miss":
        points, mask = replay.trajectory[slots, :, :3], replay.mask[slots]
        outcome = task.miss_vectors(points, mask, relabel.stored_launches(features), target, config.action_frame)
    return sac.Transitions(
        obs=obs, action=action, next_obs=next_obs,
        reward=reward,
        done=replay.done[slots],
        weight=fresh_weight(history, available[:, :n]) if observation.reads_history(config) else jnp.ones(ids.shape, jnp.float32),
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


def _nan_metrics(keys) -> dict:
    return {k: jnp.full((), jnp.nan, jnp.float32) for k in keys}


def bank_rows(config: TrainConfig) -> int:
    """How many of each SAC batch's rows are the bank's random launches (``bank_share``): never
    all of them."""
    return min(round(config.bank_share * config.sac.batch_size), config.sac.batch_size - 1)


def sac_updates(
    state: TrainState, rng: jax.Array, config: TrainConfig, practice: bank.PracticeBank | None = None
) -> tuple[TrainState, dict]:
    """The state after G SAC gradient steps on uniform replay samples, once ``learning_starts``
    throws are held; their histories' latents come from one ``latent_table`` where that encodes
    less. With ``bank_share``, ``bank_rows`` of each batch are transitions of the bank ``practice``
    (``bank_transitions``) in place of replay samples.

    Metrics (``SAC_METRICS``) are the means over the G steps, NaN when no step ran.
    """
    banked = bank_rows(config)
    if banked and not isinstance(practice, bank.PracticeBank):
        raise ValueError("bank_share draws SAC rows from the estimator's bank: pass it as practice")

    reader = state.estimator

    def run(agent):
        table = latent_table(state.vae, state.replay, config) if uses_latent_table(config) else None

        def one(agent, key):
            s_rng, u_rng = jax.random.split(key)
            ids = rb.sample(state.replay, s_rng, config.sac.batch_size - banked)
            # folded, not split: without relabelling every other draw stays what it was
            batch = sac_batch(state.vae, state.replay, ids, config, table, jax.random.fold_in(key, 2), reader)
            if banked:
                extra = bank.bank_transitions(practice, reader, jax.random.fold_in(key, 3), banked, config, state.vae)
                batch = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), batch, extra)
            return sac.update(agent, batch, u_rng, config.sac, critic_value(config))

        agent, m = jax.lax.scan(one, agent, jax.random.split(rng, config.gradient_steps))
        return agent, jax.tree.map(jnp.mean, m)

    def skip(agent):
        return agent, _nan_metrics(SAC_METRICS)

    if config.gradient_steps:
        agent, metrics = jax.lax.cond(state.replay.count >= config.learning_starts, run, skip, state.sac)
    else:
        agent, metrics = skip(state.sac)
    return state.replace(sac=agent), metrics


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
    return config.encodes and config.history > 0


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


def new_envs(rng: jax.Array, config: TrainConfig) -> Envs:
    """Environments at the start of a round of episodes: training designs drawn at random from the
    store, empty histories, new tasks."""
    d_rng, l_rng, t_rng = jax.random.split(rng, 3)
    B = config.envs
    return Envs(
        design=jax.random.randint(d_rng, (B,), 0, config.designs),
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


def env_step(state: TrainState, fleet: Fleet, rng: jax.Array, config: TrainConfig) -> tuple[TrainState, dict]:
    """Act in every environment, throw, store the throws; the agent and the VAE are not updated."""
    act_rng, random_rng, env_rng = jax.random.split(rng, 3)
    envs, B = state.envs, config.envs
    throw_number = state.step % config.episode_throws
    history = acting_history(state, config)
    features = task.task_features(envs.launch, envs.target)
    state_features = observation.state_task(fleet, envs.design, envs.launch, envs.target, config)
    obs = observation.observe(state.vae, state.estimator, state_features, *rb.lookup(state.replay, history), config)
    random = jax.random.uniform(random_rng, (B, relabel.ACTION_DIM), minval=-1.0, maxval=1.0)
    policy = sac.act(state.sac, obs, act_rng, config.sac)
    action = jnp.where(state.replay.count >= config.learning_starts, policy, random)
    flight = relabel.fly(fleet, envs.design, action, envs.launch, envs.target, config)
    reward = task.reward(flight, features)

    done = throw_number == config.episode_throws - 1
    fresh = new_envs(env_rng, config)
    next_design = jnp.where(done, fresh.design, envs.design)  # as advance_envs draws it
    next_features = observation.state_task(fleet, next_design, fresh.launch, fresh.target, config)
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


def new_replay(capacity: int, config: TrainConfig) -> rb.Replay:
    """An empty replay of ``capacity`` throws, its states ``task_dim`` wide."""
    points = config.flight.record_points
    return rb.init(
        capacity, config.history, relabel.ACTION_DIM, points, TRAJECTORY_FEATURES, observation.task_dim(config)
    )
