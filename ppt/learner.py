"""The pure training program: one train state, one fused step, ``make_train(config)``.

A training step, all inside one ``jit``: encode each environment's previous throws with the
current VAE -> act -> throw ``envs`` planes in MJX -> store the throws -> G SAC gradient steps
(``lax.scan``; each samples transitions and encodes their histories with the current VAE) ->
VAE Adam steps on the newest k trajectories when due. ``make_train`` returns pure functions;
the host loop (``ppt.train``) only logs, evaluates, checkpoints and draws, and
``jax.jit(jax.vmap(trainer.train))`` trains many seeds at once.

The two settings differ only in where the history comes from: ``onestep`` reads it from the
plane store (per design, the ids of its last n throws, kept across episodes); ``multistep``
keeps it per environment and empties it when an episode of ``history + 1`` throws begins.
All environments run their episodes in lockstep, so every step has one throw number.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from ppt import replay as rb
from ppt import sac, task, vae
from ppt.config import TrainConfig
from ppt.model import Fleet
from ppt.throw import TRAJECTORY_FEATURES, launch_from_action, throw

ACTION_DIM = 3


@struct.dataclass
class Envs:
    """The parallel environments, (B, ...) each."""

    design: jax.Array  # (B,) int32 index into the training fleet
    history: jax.Array  # (B, n) int32 throw ids (multistep; unused in onestep)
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


class Trainer(NamedTuple):
    """Pure functions of one run (see the module doc)."""

    init: Any  # rng -> TrainState
    chunk: Any  # TrainState -> (TrainState, metrics (log_every,) each)
    evaluate: Any  # (TrainState, Fleet, rng) -> rewards (episodes, throws)
    train: Any  # rng -> (TrainState, metrics (steps,) each)


def latents(vae_state: vae.VAEState, replay: rb.Replay, ids: jax.Array, config: TrainConfig) -> jax.Array:
    """VAE means (..., latent) of throws ``ids`` (...); zero where a throw is missing."""
    if ids.size == 0:
        return jnp.zeros((*ids.shape, config.vae.latent), jnp.float32)
    trajectory, mask, available = rb.lookup(replay, ids)
    return _encode(vae_state, trajectory, mask, available, config)


def _encode(vae_state, trajectory, mask, available, config: TrainConfig) -> jax.Array:
    shape = available.shape
    flat = lambda x: x.reshape(-1, *x.shape[len(shape) :])  # noqa: E731
    mu, _ = vae.encode(vae_state, flat(trajectory), flat(mask), config.vae)
    mu = jax.lax.stop_gradient(mu.reshape(*shape, -1))
    return jnp.where(available[..., None], mu, 0.0)


def push_store(store: jax.Array, design: jax.Array, ids: jax.Array) -> jax.Array:
    """The plane store (D, n) after throws ``ids`` (B,) of designs ``design`` (B,), in env order."""
    D, n = store.shape
    if n == 0:
        return store
    onehot = (design[:, None] == jnp.arange(D)[None]).astype(jnp.int32)  # (B, D)
    after = jnp.flip(jnp.cumsum(jnp.flip(onehot, 0), 0), 0) - onehot  # same-design throws later in the batch
    later = jnp.take_along_axis(after, design[:, None], 1)[:, 0]
    shift = jnp.minimum(onehot.sum(0), n)  # (D,)
    src = jnp.arange(n)[None] + shift[:, None]
    kept = jnp.where(src < n, jnp.take_along_axis(store, jnp.minimum(src, n - 1), 1), rb.MISSING)
    position = jnp.where(later < n, n - 1 - later, n)  # n: dropped, older than the newest n
    return kept.at[design, position].set(ids, mode="drop")


def _metrics_nan(keys) -> dict:
    return {k: jnp.full((), jnp.nan, jnp.float32) for k in keys}


SAC_METRICS = ("critic_loss", "actor_loss", "temperature", "entropy", "q", "temperature_loss")


def make_train(config: TrainConfig, fleet: Fleet, vae_init: vae.VAEState | None = None) -> Trainer:
    """Pure training functions for ``config`` on the training designs ``fleet``.

    vae_init: a pretrained VAE; without one the VAE starts fresh, its normalization fitted to a
      first batch of random throws.
    """
    if fleet.num_designs != config.designs:
        raise ValueError(f"the fleet has {fleet.num_designs} designs, the config {config.designs}")
    B, n, G = config.envs, config.history, config.gradient_steps
    k, episode = config.vae_update_every, config.episode_throws
    bounds = config.task.bounds
    obs_dim = task.TASK_FEATURES + n * config.vae.latent
    onestep = config.setting == "onestep"

    def fly(fleet_: Fleet, design, action, launch, target):
        physical = task.scale_action(action, bounds)
        return throw(fleet_.take(design), launch_from_action(physical, launch, bounds), target, config.flight)

    def new_envs(rng) -> Envs:
        d_rng, l_rng, t_rng = jax.random.split(rng, 3)
        return Envs(
            design=jax.random.randint(d_rng, (B,), 0, config.designs),
            history=jnp.full((B, n), rb.MISSING, jnp.int32),
            launch=task.sample_launches(l_rng, B, config.task),
            target=task.sample_targets(t_rng, B, config.task),
        )

    def init(rng) -> TrainState:
        sac_rng, vae_rng, env_rng, probe_rng, state_rng = jax.random.split(rng, 5)
        if vae_init is None:
            probe = new_envs(probe_rng)
            action = jax.random.uniform(probe_rng, (B, ACTION_DIM), minval=-1.0, maxval=1.0)
            flight = fly(fleet, probe.design, action, probe.launch, probe.target)
            vae_state = vae.init(vae_rng, flight.trajectory, flight.mask, config.vae)
        else:
            vae_state = vae_init
        return TrainState(
            sac=sac.init(sac_rng, obs_dim, ACTION_DIM, config.sac),
            vae=vae_state,
            replay=rb.init(config.replay_capacity, n, ACTION_DIM, config.flight.record_points, TRAJECTORY_FEATURES),
            plane_store=jnp.full((config.designs, n), rb.MISSING, jnp.int32),
            envs=new_envs(env_rng),
            rng=state_rng,
            step=jnp.zeros((), jnp.int32),
            vae_updates=jnp.zeros((), jnp.int32),
        )

    def sac_batch(state: TrainState, ids: jax.Array) -> sac.Transitions:
        r = state.replay
        slots = ids % r.capacity
        history = r.history[slots]  # (N, n)
        # Multistep also needs the next state's history: this one shifted, with the throw itself last.
        wanted = history if onestep else jnp.concatenate([history, ids[:, None]], axis=1)
        trajectory, mask, available = rb.lookup(r, wanted)
        z = _encode(state.vae, trajectory, mask, available, config) if n else jnp.zeros((*wanted.shape, 0))
        obs = task.observation(r.task[slots], z[:, :n])
        next_obs = obs if onestep else task.observation(r.next_task[slots], z[:, 1:])
        fresh = jnp.all(available[:, :n] | (history == rb.MISSING), axis=1)
        return sac.Transitions(
            obs=obs, action=r.action[slots], reward=r.reward[slots], next_obs=next_obs,
            done=r.done[slots], weight=fresh.astype(jnp.float32),
        )  # fmt: skip

    def sac_updates(state: TrainState, rng) -> tuple[sac.SACState, dict]:
        def one(agent, key):
            s_rng, u_rng = jax.random.split(key)
            ids = rb.sample(state.replay, s_rng, config.sac.batch_size)
            return sac.update(agent, sac_batch(state, ids), u_rng, config.sac)

        def run(agent):
            agent, m = jax.lax.scan(one, agent, jax.random.split(rng, G))
            return agent, jax.tree.map(jnp.mean, m)

        def skip(agent):
            return agent, _metrics_nan(SAC_METRICS)

        if G == 0:
            return skip(state.sac)
        return jax.lax.cond(state.replay.count >= config.learning_starts, run, skip, state.sac)

    def vae_updates(state: TrainState, rng) -> tuple[vae.VAEState, jax.Array, dict]:
        """Adam steps on consecutive runs of k throws completed by this step's batch."""
        count = state.replay.count
        runs = max(1, B // k)
        due = jnp.asarray(True) if k <= B else (count % k == 0)

        def one(v, j):
            ids = count - (runs - j) * k + jnp.arange(k)
            trajectory, mask, _ = rb.lookup(state.replay, ids)
            v, m = vae.update(v, trajectory, mask, jax.random.fold_in(rng, j), config.vae)
            return v, m["loss"]

        def run(v):
            v, losses = jax.lax.scan(one, v, jnp.arange(runs))
            return v, jnp.mean(losses)

        v, loss = jax.lax.cond(due, run, lambda v: (v, jnp.full((), jnp.nan, jnp.float32)), state.vae)
        return v, state.vae_updates + jnp.where(due, runs, 0), {"vae_loss": loss}

    def step(state: TrainState, _) -> tuple[TrainState, dict]:
        rng, act_rng, random_rng, env_rng, sac_rng, vae_rng = jax.random.split(state.rng, 6)
        envs = state.envs
        throw_number = state.step % episode
        history = state.plane_store[envs.design] if onestep else envs.history
        features = task.task_features(envs.launch, envs.target)
        obs = task.observation(features, latents(state.vae, state.replay, history, config))
        random = jax.random.uniform(random_rng, (B, ACTION_DIM), minval=-1.0, maxval=1.0)
        policy = sac.act(state.sac, obs, act_rng, config.sac)
        action = jnp.where(state.replay.count >= config.learning_starts, policy, random)
        flight = fly(fleet, envs.design, action, envs.launch, envs.target)
        reward = task.reward(flight, features)

        done = throw_number == episode - 1
        fresh = new_envs(env_rng)
        next_launch, next_target = fresh.launch, fresh.target
        next_features = task.task_features(next_launch, next_target)
        replay, ids = rb.add(
            state.replay, features, next_features, action, reward, jnp.broadcast_to(done, (B,)),
            history, flight.trajectory, flight.mask,
        )  # fmt: skip
        next_history = jnp.where(done, fresh.history, rb.shift_in(envs.history, ids))
        next_envs = Envs(
            design=jnp.where(done, fresh.design, envs.design),
            history=next_history,
            launch=next_launch,
            target=next_target,
        )
        store = push_store(state.plane_store, envs.design, ids) if onestep else state.plane_store
        state = state.replace(replay=replay, plane_store=store, envs=next_envs, rng=rng, step=state.step + 1)
        agent, sac_metrics = sac_updates(state, sac_rng)
        vae_state, vae_count, vae_metrics = vae_updates(state, vae_rng)
        state = state.replace(sac=agent, vae=vae_state, vae_updates=vae_count)
        metrics = {
            "reward": jnp.mean(reward),
            "miss": jnp.mean(-reward),
            "throw_number": throw_number + 1,
            "diverged": jnp.mean(flight.diverged.astype(jnp.float32)),
            "landed": jnp.mean(flight.landed.astype(jnp.float32)),
            "history_filled": jnp.mean(jnp.sum(history >= 0, axis=-1)) if n else jnp.zeros(()),
            **sac_metrics,
            **vae_metrics,
        }
        return state, metrics

    def chunk(state: TrainState) -> tuple[TrainState, dict]:
        return jax.lax.scan(step, state, None, length=config.log_every)

    def evaluate(state: TrainState, eval_fleet: Fleet, rng) -> jax.Array:
        """Deterministic-policy rewards (episodes, n + 1) on ``eval_fleet``: each episode throws one
        plane n + 1 times at fresh targets, its history filled throw by throw from empty."""
        designs = eval_fleet.num_designs
        per_design = config.eval_episodes // designs
        design = jnp.tile(jnp.arange(designs), per_design)
        E = design.shape[0]
        points = config.flight.record_points
        buffer = (
            jnp.zeros((E, n, points, TRAJECTORY_FEATURES)),
            jnp.zeros((E, n, points), bool),
            jnp.zeros((E, n), bool),
        )

        def one_throw(carry, key):
            trajectory, mask, available = carry
            l_rng, t_rng = jax.random.split(key)
            launch = task.sample_launches(l_rng, E, config.task)
            target = task.sample_targets(t_rng, E, config.task)
            features = task.task_features(launch, target)
            z = _encode(state.vae, trajectory, mask, available, config) if n else jnp.zeros((E, 0, 0))
            action = sac.act(state.sac, task.observation(features, z), None, config.sac)
            flight = fly(eval_fleet, design, action, launch, target)
            shift = lambda old, new: jnp.concatenate([old[:, 1:], new[:, None]], axis=1)  # noqa: E731
            carry = (
                (shift(trajectory, flight.trajectory), shift(mask, flight.mask), shift(available, jnp.ones(E, bool)))
                if n
                else carry
            )
            return carry, task.reward(flight, features)

        _, rewards = jax.lax.scan(one_throw, buffer, jax.random.split(rng, n + 1))
        return rewards.T

    def train(rng) -> tuple[TrainState, dict]:
        state = init(rng)
        state, metrics = jax.lax.scan(lambda s, _: chunk(s), state, None, length=config.chunks)
        return state, jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), metrics)

    return Trainer(init=init, chunk=chunk, evaluate=evaluate, train=train)
