"""The pure training program: one fused step, ``make_train(config, fleet)``.

A training step, all inside one ``jit``: encode each environment's previous throws with the
current VAE -> act -> throw ``envs`` planes in MJX -> store the throws -> G SAC gradient steps
(``lax.scan``; each samples transitions and encodes their histories with the current VAE) ->
VAE Adam steps on the newest k trajectories when due. Each stage is a module-level pure function
of its own module (``ppt.learn.updates``: the step and the updates; ``ppt.learn.bank``: the
estimator's practice; ``ppt.learn.evaluation``: ``evaluate``); this module only assembles them
(``train_step``, ``init_state``, ``run_chunk``) and ``make_train`` binds them to a config and a
fleet. The host loop (``ppt.train``) logs, evaluates, checkpoints and draws, and
``jax.jit(jax.vmap(trainer.train, in_axes=(0, None)))(rngs, trainer.data)`` trains many seeds at once.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ppt.learn import bank, estimator, evaluation, observation, relabel, sac, task, updates, vae
from ppt.learn import replay as rb
from ppt.learn.config import TrainConfig
from ppt.sim.model import Fleet

MISS_DIM = 3  # a miss vector's numbers (``task.miss_vectors``)


class TrainData(NamedTuple):
    """What a run trains on, handed to its programs as arguments. Closed over instead, the arrays
    would be compiled into every program as constants: the fast preset's bank alone (4,096 planes
    x 10 recorded throws) is over 100 MB, and a program's compile time grew with it."""

    fleet: Fleet  # the training designs
    practice: bank.PracticeBank | None  # the estimator's bank, where the state holds an estimate


class Trainer(NamedTuple):
    """Pure functions of one run, bound to its config, and the data they take (``data``)."""

    init: Callable  # (rng, TrainData) -> TrainState
    chunk: Callable  # (TrainState, TrainData) -> (TrainState, metrics (log_every,) each)
    evaluate: Callable  # (TrainState, Fleet, rng) -> rewards (episodes, throws)
    train: Callable  # (rng, TrainData) -> (TrainState, metrics (steps,) each)
    data: TrainData


def train_step(
    state: updates.TrainState, fleet: Fleet, config: TrainConfig, practice: bank.PracticeBank | None
) -> tuple[updates.TrainState, dict]:
    """One fused training step: throw and store, then SAC and VAE updates on the new replay; where
    the state holds an estimate the estimator practises on the bank ``practice`` first."""
    rng, env_rng, sac_rng, vae_rng = jax.random.split(state.rng, 4)
    state, metrics = updates.env_step(state.replace(rng=rng), fleet, env_rng, config)
    if config.estimates:  # before SAC, which reads its states with the estimator
        key = jax.random.fold_in(sac_rng, 1)
        reader, metrics["estimator_loss"] = bank.estimator_practice(
            state.estimator, practice, key, config.estimator.updates, config
        )
        state = state.replace(estimator=reader)
    state, sac_metrics = updates.sac_updates(state, sac_rng, config, practice)
    vae_state, vae_count, vae_metrics = updates.vae_updates(state, vae_rng, config)
    state = state.replace(vae=vae_state, vae_updates=vae_count)
    return state, {**metrics, **sac_metrics, **vae_metrics}


def init_state(
    rng: jax.Array,
    fleet: Fleet,
    config: TrainConfig,
    vae_init: vae.VAEState | None = None,
    *,
    practice: bank.PracticeBank | None,
) -> updates.TrainState:
    """A fresh run. Without ``vae_init`` the VAE starts fresh, its normalization fitted to a first
    batch of random throws of the training designs; so is the estimator's (``identity=estimate``),
    which then takes ``estimator.pretrain`` practice steps on the bank ``practice``."""
    sac_rng, vae_rng, env_rng, probe_rng, action_rng, state_rng = jax.random.split(rng, 6)
    estimates = config.estimates
    if vae_init is None or estimates:
        probe = updates.new_envs(probe_rng, config)
        action = jax.random.uniform(action_rng, (config.envs, relabel.ACTION_DIM), minval=-1.0, maxval=1.0)
        flight = relabel.fly(fleet, probe.design, action, probe.launch, probe.target, config)
    vae_state = vae.init(vae_rng, flight.trajectory, flight.mask, config.vae) if vae_init is None else vae_init
    reader = None
    if estimates:
        design = task.design_slice(config.ranges).stop - task.TASK_FEATURES
        reader = estimator.init(jax.random.fold_in(rng, 1), flight.trajectory, flight.mask, design)
    n = config.history
    replay = updates.new_replay(config.replay_capacity, config)
    if estimates and config.estimator.pretrain:
        key = jax.random.fold_in(rng, 2)
        reader, _ = bank.estimator_practice(reader, practice, key, config.estimator.pretrain, config)
    return updates.TrainState(
        sac=sac.init(
            sac_rng,
            observation.obs_dim(config),
            relabel.ACTION_DIM,
            config.sac,
            MISS_DIM if config.critic == "miss" else None,
        ),
        vae=vae_state,
        replay=replay,
        plane_store=jnp.full((config.designs, n), rb.MISSING, jnp.int32),
        envs=updates.new_envs(env_rng, config),
        rng=state_rng,
        step=jnp.zeros((), jnp.int32),
        vae_updates=jnp.zeros((), jnp.int32),
        estimator=reader,
    )


def run_chunk(
    state: updates.TrainState, fleet: Fleet, config: TrainConfig, practice: bank.PracticeBank | None
) -> tuple[updates.TrainState, dict]:
    """``log_every`` training steps; metrics (log_every,) each."""
    return jax.lax.scan(lambda s, _: train_step(s, fleet, config, practice), state, None, length=config.log_every)


def make_train(
    config: TrainConfig,
    fleet: Fleet,
    vae_init: vae.VAEState | None = None,
    practice: bank.PracticeBank | None = None,
) -> Trainer:
    """The pure training functions of ``config`` on the training designs ``fleet``.

    vae_init: a pretrained VAE; without one the VAE starts fresh (see ``init_state``).
    practice: the estimator's bank (``ppt.host.practice_source``): throws of its ``estimator.designs``
      planes of its own, or of the training planes; None where the state holds no estimate.
    """
    if fleet.num_designs != config.designs:
        raise ValueError(f"the fleet has {fleet.num_designs} designs, the config {config.designs}")
    if not isinstance(practice, bank.PracticeBank | None):
        raise ValueError(f"practice must be the estimator's bank (a PracticeBank), got a {type(practice).__name__}")
    wanted = (config.estimator.designs or config.designs) if config.estimates else 0
    have = 0 if practice is None else practice.num_designs
    if have != wanted:
        got = "none" if practice is None else f"a bank of {have} planes"
        want = f"a bank of {wanted} planes" if wanted else "none"
        raise ValueError(f"practice: got {got}, identity and estimator.designs ask for {want}")
    given = TrainData(fleet, practice)

    def init(rng: jax.Array, data: TrainData) -> updates.TrainState:
        return init_state(rng, data.fleet, config, vae_init, practice=data.practice)

    def chunk(state: updates.TrainState, data: TrainData) -> tuple[updates.TrainState, dict]:
        return run_chunk(state, data.fleet, config, data.practice)

    def train(rng: jax.Array, data: TrainData) -> tuple[updates.TrainState, dict]:
        state, metrics = jax.lax.scan(lambda s, _: chunk(s, data), init(rng, data), None, length=config.chunks)
        return state, jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), metrics)

    evaluate = functools.partial(evaluation.evaluate, config=config)
    return Trainer(init=init, chunk=chunk, evaluate=evaluate, train=train, data=given)
