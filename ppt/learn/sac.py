"""Soft Actor-Critic in pure JAX (Haarnoja et al. 2018, with the automatic temperature).

Follows stable-baselines3's SAC, which the paper used: twin critics with Polyak-averaged targets,
a tanh-Gaussian actor, a learned temperature with target entropy -|A|, and per gradient step the
order temperature -> critics -> actor -> targets. Every function is pure; ``update`` can be
scanned for G gradient steps inside a jitted training step.

Transitions carry a ``weight`` (1 for a usable transition, 0 otherwise): losses are weighted
means, so a replay sample whose inputs went stale can be dropped without changing shapes.

Beyond stable-baselines3, an *outcome critic* for tasks whose every transition ends and whose
reward is a known function of a recorded outcome: each critic regresses the outcome (K numbers
per transition, ``Transitions.outcome``) instead of the reward, and Q is that function of its
prediction (``update``'s ``value``). A smooth outcome is learned more precisely than a reward
with a kink at its best action (minus a distance is a cone), and the actor climbs the same Q.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from ppt.learn.networks import Actor, Critics, deterministic_action, sample_tanh_gaussian

# The critics in the ensemble: the Q target and the actor take their minimum (clipped double Q),
# the outcome critics' prediction their mean. Five were no better for the fitted agent (notebook 07).
CRITICS = 2


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Defaults are stable-baselines3's (learning rate 3e-4, batch 256, tau 0.005, gamma 0.99,
    two 256-unit layers, initial temperature 1, target entropy -|A|)."""

    learning_rate: float = 3e-4
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.99
    hidden: tuple[int, ...] = (256, 256)
    initial_temperature: float = 1.0

    def __post_init__(self):
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not (0 < self.tau <= 1):
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if not (0 <= self.gamma < 1):
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be one or more positive widths, got {self.hidden}")
        if not (np.isfinite(self.initial_temperature) and self.initial_temperature > 0):
            raise ValueError(f"initial_temperature must be > 0, got {self.initial_temperature}")


@struct.dataclass
class Transitions:
    """A batch of transitions, (N, ...) each."""

    obs: jax.Array  # (N, O)
    action: jax.Array  # (N, A) in [-1, 1]
    reward: jax.Array  # (N,)
    next_obs: jax.Array  # (N, O)
    done: jax.Array  # (N,) bool: no bootstrap
    weight: jax.Array  # (N,) 0 or 1
    outcome: jax.Array | None = None  # (N, K): what an outcome critic regresses


@struct.dataclass
class SACState:
    actor: Any
    critic: Any
    target_critic: Any
    log_temperature: jax.Array
    actor_opt: Any
    critic_opt: Any
    temperature_opt: Any


def _nets(config: SACConfig, action_dim: int, outcome_dim: int | None = None) -> tuple[Actor, Critics]:
    return Actor(config.hidden, action_dim), Critics(config.hidden, CRITICS, outcome_dim)


def _optimizer(config: SACConfig) -> optax.GradientTransformation:
    return optax.adam(config.learning_rate)


def init(rng: jax.Array, obs_dim: int, action_dim: int, config: SACConfig, outcome_dim: int | None = None) -> SACState:
    """A fresh agent; with ``outcome_dim`` K its critics predict K outcomes, not Q (see the module)."""
    actor, critics = _nets(config, action_dim, outcome_dim)
    a_rng, c_rng = jax.random.split(rng)
    actor_params = actor.init(a_rng, jnp.zeros((1, obs_dim)))["params"]
    critic_params = critics.init(c_rng, jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim)))["params"]
    log_temperature = jnp.log(jnp.asarray(config.initial_temperature, jnp.float32))
    opt = _optimizer(config)
    return SACState(
        actor=actor_params,
        critic=critic_params,
        target_critic=critic_params,
        log_temperature=log_temperature,
        actor_opt=opt.init(actor_params),
        critic_opt=opt.init(critic_params),
        temperature_opt=opt.init(log_temperature),
    )


def _action_dim(state: SACState) -> int:
    return jax.tree.leaves(state.actor)[-1].shape[-1] // 2  # the last layer's kernel (H, 2A): mean and log std


def act(state: SACState, obs: jax.Array, rng: jax.Array | None, config: SACConfig) -> jax.Array:
    """Actions in [-1, 1] (..., A): sampled with ``rng``, the policy's mode without."""
    actor, _ = _nets(config, _action_dim(state))
    mean, log_std = actor.apply({"params": state.actor}, obs)
    if rng is None:
        return deterministic_action(mean)
    return sample_tanh_gaussian(rng, mean, log_std)[0]


def predicted_outcome(state: SACState, obs: jax.Array, action: jax.Array, config: SACConfig) -> jax.Array:
    """(N, K) the outcome critics' mean prediction for states (N, O) and actions (N, A)."""
    _, critics = _nets(config, action.shape[-1], _outcome_dim(state))
    return jnp.mean(critics.apply({"params": state.critic}, obs, action), axis=0)


def refine_to_zero_outcome(
    state: SACState,
    obs: jax.Array,
    action: jax.Array,
    config: SACConfig,
    steps: int,
    max_step: float = 0.05,
    correction: Callable[[jax.Array], jax.Array] | None = None,
) -> jax.Array:
    """Actions (N, A) moved towards the critics' zero outcome: ``steps`` damped Gauss-Newton steps
    on their mean predicted outcome, each at most ``max_step`` long, inside (-1, 1). For an outcome
    critic whose value is best at a zero outcome (a miss): the actor's mode is learned by ascent
    on a critic averaged over its own noise, while this reads the critic's best action directly
    at decision time, as a planner would with a learned model. States (N, O), actions (N, A).

    ``correction``: actions (N, A) -> (N, K) added to the prediction at every step, where more is
    known of each state's outcomes than the critics learned (``ppt.learn.residual``); constant in
    the step's Jacobian."""

    def outcome(o, a):  # (O,), (A,) -> (K,) twice: jacfwd's output and, as its aux, the value
        m = predicted_outcome(state, o[None], a[None], config)[0]
        return m, m

    def step(a, _):
        J, m = jax.vmap(jax.jacfwd(outcome, argnums=1, has_aux=True))(obs, a)  # (N, K, A), (N, K): one pass
        if correction is not None:
            m = m + jax.lax.stop_gradient(correction(a))
        JtJ = jnp.einsum("nka,nkb->nab", J, J) + 1e-4 * jnp.eye(a.shape[-1])
        delta = -jnp.linalg.solve(JtJ, jnp.einsum("nka,nk->na", J, m)[..., None])[..., 0]
        length = jnp.linalg.norm(delta, axis=-1, keepdims=True)
        delta = delta * jnp.minimum(1.0, max_step / jnp.maximum(length, 1e-12))
        return jnp.clip(a + delta, -1.0 + 1e-6, 1.0 - 1e-6), None

    return jax.lax.scan(step, action, None, length=steps)[0]


def _weighted_mean(x: jax.Array, weight: jax.Array) -> jax.Array:
    return jnp.sum(x * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def _outcome_dim(state: SACState) -> int:
    return jax.tree.leaves(state.critic)[-1].shape[-1]  # the last layer's kernel (count, H, K)


def update(
    state: SACState,
    batch: Transitions,
    rng: jax.Array,
    config: SACConfig,
    value: Callable[[jax.Array], jax.Array] | None = None,
) -> tuple[SACState, dict]:
    """One gradient step on temperature, critics and actor, then the Polyak target update.

    ``value``: for an outcome critic (``init``'s ``outcome_dim``), Q of predicted outcomes
    (..., K) -> (...), which must be the reward of the outcome: the critics regress
    ``batch.outcome`` and no transition bootstraps (every one ends; ``gamma`` is unused)."""
    action_dim = batch.action.shape[-1]
    actor, critics = _nets(config, action_dim, None if value is None else _outcome_dim(state))
    opt = _optimizer(config)
    pi_rng, next_rng = jax.random.split(rng)
    w = batch.weight.astype(batch.reward.dtype)

    def policy(params, obs, key):
        mean, log_std = actor.apply({"params": params}, obs)
        return sample_tanh_gaussian(key, mean, log_std)

    # Temperature, on the current policy's entropy (as stable-baselines3 does first).
    pi_action, log_prob = policy(state.actor, batch.obs, pi_rng)
    target_entropy = -float(action_dim)  # stable-baselines3's; -6, -9 and 0 gained nothing (notebook 06, 07)

    def temperature_loss(log_t):
        return -_weighted_mean(log_t * jax.lax.stop_gradient(log_prob + target_entropy), w)

    t_loss, t_grad = jax.value_and_grad(temperature_loss)(state.log_temperature)
    t_update, temperature_opt = opt.update(t_grad, state.temperature_opt)
    log_temperature = optax.apply_updates(state.log_temperature, t_update)
    temperature = jnp.exp(state.log_temperature)  # this step uses the temperature before its update

    q_of = (lambda prediction: prediction) if value is None else value  # noqa: E731
    if value is None:  # critics towards the soft Bellman target of the target networks
        next_action, next_log_prob = policy(state.actor, batch.next_obs, next_rng)
        next_q = jnp.min(critics.apply({"params": state.target_critic}, batch.next_obs, next_action), axis=0)
        soft_next = next_q - temperature * next_log_prob
        target = batch.reward + config.gamma * (1.0 - batch.done.astype(w.dtype)) * soft_next
    else:  # outcome critics towards the outcome
        target = batch.outcome
    target = jax.lax.stop_gradient(target)

    def squared_error(prediction):  # (count, N) or (count, N, K) -> (count, N)
        error = (prediction - target) ** 2
        return error if value is None else jnp.sum(error, axis=-1)

    def critic_loss(params):
        prediction = critics.apply({"params": params}, batch.obs, batch.action)
        loss = 0.5 * jnp.sum(jax.vmap(lambda e: _weighted_mean(e, w))(squared_error(prediction)))
        return loss, q_of(prediction)

    (c_loss, q), c_grad = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)
    c_update, critic_opt = opt.update(c_grad, state.critic_opt)
    critic = optax.apply_updates(state.critic, c_update)

    # Actor, against the updated critics.
    def actor_loss(params):
        action, lp = policy(params, batch.obs, pi_rng)
        q_pi = jnp.min(q_of(critics.apply({"params": critic}, batch.obs, action)), axis=0)
        return _weighted_mean(temperature * lp - q_pi, w), lp

    (a_loss, lp), a_grad = jax.value_and_grad(actor_loss, has_aux=True)(state.actor)
    a_update, actor_opt = opt.update(a_grad, state.actor_opt)
    actor_params = optax.apply_updates(state.actor, a_update)

    target_critic = optax.incremental_update(critic, state.target_critic, config.tau)
    new = SACState(
        actor=actor_params,
        critic=critic,
        target_critic=target_critic,
        log_temperature=log_temperature,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        temperature_opt=temperature_opt,
    )
    metrics = {
        "critic_loss": c_loss,
        "actor_loss": a_loss,
        "temperature": temperature,
        "entropy": -_weighted_mean(lp, w),
        "q": _weighted_mean(jnp.mean(q, axis=0), w),
        "temperature_loss": t_loss,
    }
    return new, metrics
