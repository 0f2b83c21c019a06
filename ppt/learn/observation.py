"""What the agent's state holds of the plane, as ``config.identity`` says: per previous throw its VAE
latent or a summary (``throw_features``), or the design's parameters, which the replay stores beside
each state's task features (``state_task``), or those parameters as the estimator reads them from
the previous throws (``estimated_state``), or nothing more. One interface, so that training, the
SAC batches, the bank's transitions and evaluation build a state the same way (``observe``,
``state_of``) and agree on its size (``obs_dim``, ``task_dim``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ppt.learn import estimator, task, vae
from ppt.learn.config import FITTED_IDENTITIES, TrainConfig
from ppt.sim.model import Fleet, PhysicsConfig


def throw_dim(config: TrainConfig) -> int:
    """Numbers per previous throw in the agent's state: a latent, a summary, or none."""
    if config.encodes:
        return config.vae.latent
    return task.SUMMARY_FEATURES if config.identity == "summary" else 0


def reads_history(config: TrainConfig) -> bool:
    """Whether a state's numbers come from the throws it refers to (so a replay that overwrote one
    of them no longer holds that state)."""
    return config.history > 0 and (throw_dim(config) > 0 or config.estimates)


def stores_design(config: TrainConfig) -> bool:
    """Whether the replay keeps each state's design parameters: the state of ``privileged``."""
    return config.identity == "privileged"


def task_dim(config: TrainConfig) -> int:
    """Numbers per state that the replay stores: the task features and (``stores_design``) the design's parameters."""
    return task.design_slice(config.ranges).stop if stores_design(config) else task.TASK_FEATURES


def obs_dim(config: TrainConfig) -> int:
    """Numbers in the agent's state: the task features, the design's parameters where it holds
    them (true, or where it ``estimates`` estimated, then one number: the fraction of the history
    held), then each previous throw's ``throw_dim``."""
    design = task.design_slice(config.ranges).stop - task.TASK_FEATURES if config.identity in FITTED_IDENTITIES else 0
    return task.TASK_FEATURES + design + config.estimates + config.history * throw_dim(config)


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
    if config.encodes:
        return encode_available(vae_state, trajectory, mask, available, config)
    if config.identity == "summary":
        dt = PhysicsConfig().timestep  # every run flies the default physics
        interval = config.flight.record_every(dt) * dt
        return jnp.where(available[..., None], task.throw_summary(trajectory, mask, interval), 0.0)
    return jnp.zeros((*available.shape, 0), jnp.float32)


def estimated_state(
    estimator_state: estimator.EstimatorState, features, trajectory, mask, available, config: TrainConfig
) -> jax.Array:
    """(N, ``obs_dim``) an ``identity=estimate`` state: the task features ``features`` (N, task_dim),
    the design estimated from the n throws (N, n, T, F) of its history, held where ``available``
    (N, n), and the fraction held. The agent does not train the estimator: no gradient flows back.
    With ``vae+estimate`` the state's latents (``throw_features``) come after these."""
    guess = jax.lax.stop_gradient(estimator.estimate(estimator_state, trajectory, mask, available))
    held = jnp.sum(available.astype(jnp.float32), axis=-1, keepdims=True) / max(available.shape[-1], 1)  # n = 0: 0
    return jnp.concatenate([features, guess, held], axis=-1)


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
