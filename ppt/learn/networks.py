"""SAC's networks: a tanh-squashed Gaussian actor and an ensemble of Q critics (Flax)."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # stable-baselines3's clip


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class Actor(nn.Module):
    """obs (..., O) -> Gaussian mean and log std (..., A) before the tanh."""

    hidden: Sequence[int]
    action_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_dim)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class Critics(nn.Module):
    """(obs (..., O), action (..., A)) -> Q values (count, ...), one independent MLP per critic;
    with ``outputs`` K, K numbers each (count, ..., K)."""

    hidden: Sequence[int]
    count: int = 2
    outputs: int | None = None

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.count,
        )
        out = ensemble(self.hidden, self.outputs or 1)(jnp.concatenate([obs, action], axis=-1))
        return out[..., 0] if self.outputs is None else out


def _log_one_minus_tanh_sq(u: jax.Array) -> jax.Array:
    """log(1 - tanh(u)^2), stable for large |u|."""
    return 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def sample_tanh_gaussian(rng: jax.Array, mean: jax.Array, log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A reparameterized action in (-1, 1) (..., A) and its log-probability (...)."""
    u = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape, mean.dtype)
    gauss = -0.5 * ((u - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    return jnp.tanh(u), jnp.sum(gauss - _log_one_minus_tanh_sq(u), axis=-1)


def deterministic_action(mean: jax.Array) -> jax.Array:
    """The policy's mode, used in evaluation."""
    return jnp.tanh(mean)
