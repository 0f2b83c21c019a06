"""The paper's trajectory VAE in Flax: attention encoder, attention + LSTM decoder.

A trajectory is (T, 10) points (position, velocity, quaternion) with a (T,) validity mask; padding
is masked in attention, in the pooling and in the loss, so appending padding never changes a
latent. Features are normalized with statistics computed from data (``Normalizer``) and kept with
the parameters. ``VAEConfig.parts`` picks the features it sees (position, velocity, orientation or
all), sliced at its input by ``init``, ``encode`` and ``loss``: callers always pass whole points.

Choices the paper leaves open:
- pooling: the encoder's per-point features are averaged over valid points (masked mean);
- reparameterization: z = mu + sigma * eps, the standard form (the paper writes sigma^2);
- reconstruction: a Gaussian negative log-likelihood of the normalized features, summed over
  valid points and features per trajectory, so that it and the KL (summed over latents) are both
  nats per trajectory and beta = 1 is the paper's "reconstruction log-likelihood minus KL" (the
  ELBO). An average over points and features instead weighs the KL by the trajectory's number of
  valid values (about 200 times too much here), and its collapse at beta = 1 says nothing of the ELBO.
- the decoder's variance is learned, one log-variance per feature shared over points and
  trajectories. A fixed variance is the KL weight by another name (the NLL is squared error /
  (2 sigma^2) + const, so sigma with beta trains as sigma = 1 with beta * sigma^2); learning it by
  maximum likelihood leaves beta as the only weight. Per feature, because position, velocity and
  quaternion are reconstructed to different accuracies. Its variance has a floor of
  ``MIN_RECON_STD`` ** 2: a feature the decoder reproduces exactly (a constant one normalizes to 0)
  would otherwise drive its variance, and the loss, to minus infinity.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from ppt.sim.throw import TRAJECTORY_FEATURES

MIN_RECON_STD = 1e-2  # normalized units: 1% of the data's spread
# Which columns of a trajectory point (position 3, velocity 3, quaternion 4) the VAE sees.
PARTS = {"all": slice(None), "position": slice(0, 3), "velocity": slice(3, 6), "orientation": slice(6, 10)}
HEADS = 2  # attention heads of the encoder and of the decoder


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """parts: which of a trajectory point's ``TRAJECTORY_FEATURES`` numbers the VAE reads
    (``PARTS``), sliced at its input, so its normalization, its layers, a saved VAE's shapes and
    every latent agree on them; ``width`` is how many that leaves. ``hidden`` must be a multiple
    of ``HEADS``."""

    hidden: int = 16
    latent: int = 8
    beta: float = 1.0
    learning_rate: float = 1e-3
    parts: str = "all"

    def __post_init__(self):
        for name in ("hidden", "latent"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.parts not in PARTS:
            raise ValueError(f"parts must be one of {tuple(PARTS)}, got {self.parts!r}")
        if self.hidden % HEADS:
            raise ValueError(f"hidden ({self.hidden}) must be divisible by the {HEADS} attention heads")
        if not self.beta >= 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")

    @property
    def width(self) -> int:
        """Features per point that the VAE's layers see."""
        return len(range(TRAJECTORY_FEATURES)[PARTS[self.parts]])


def select(trajectories: jax.Array, config: VAEConfig) -> jax.Array:
    """The columns (..., T, width) of trajectories (..., T, features) that the VAE reads."""
    return trajectories if config.parts == "all" else trajectories[..., PARTS[config.parts]]


@struct.dataclass
class Normalizer:
    """Per-feature mean and standard deviation of valid trajectory points."""

    mean: jax.Array  # (F,)
    std: jax.Array  # (F,)

    @staticmethod
    def fit(trajectories: jax.Array, mask: jax.Array) -> Normalizer:
        w = mask[..., None].astype(trajectories.dtype)
        count = jnp.maximum(w.sum(axis=tuple(range(w.ndim - 1))), 1.0)
        mean = (trajectories * w).sum(axis=tuple(range(w.ndim - 1))) / count
        var = (((trajectories - mean) ** 2) * w).sum(axis=tuple(range(w.ndim - 1))) / count
        return Normalizer(mean=mean, std=jnp.sqrt(var) + 1e-3)

    def __call__(self, x: jax.Array) -> jax.Array:
        return (x - self.mean) / self.std


def sinusoidal_encoding(length: int, dim: int) -> jax.Array:
    """(length, dim) positional encoding of Vaswani et al."""
    position = jnp.arange(length)[:, None]
    freq = jnp.exp(-jnp.log(10000.0) * (2 * (jnp.arange(dim) // 2)) / dim)
    angle = position * freq[None]
    return jnp.where(jnp.arange(dim) % 2 == 0, jnp.sin(angle), jnp.cos(angle))


def _attention_mask(mask: jax.Array) -> jax.Array:
    return nn.make_attention_mask(mask, mask)


class Encoder(nn.Module):
    config: VAEConfig

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        """x (..., T, F) normalized, mask (..., T) -> mu, log_var (..., latent)."""
        c = self.config
        h = x + sinusoidal_encoding(x.shape[-2], x.shape[-1])
        h = nn.relu(nn.Dense(c.hidden)(h))
        h = nn.MultiHeadDotProductAttention(num_heads=HEADS, qkv_features=c.hidden)(h, h, mask=_attention_mask(mask))
        h = nn.relu(nn.Dense(c.hidden)(h))
        w = mask[..., None].astype(h.dtype)
        pooled = (h * w).sum(-2) / jnp.maximum(w.sum(-2), 1.0)
        return nn.Dense(c.latent, name="mu")(pooled), nn.Dense(c.latent, name="log_var")(pooled)


class Decoder(nn.Module):
    config: VAEConfig

    @nn.compact
    def __call__(self, z: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        """z (..., latent), mask (..., T) -> mean (..., T, F) in normalized units, log-variance (F,)."""
        c = self.config
        length = mask.shape[-1]
        h = nn.Dense(c.hidden)(z)[..., None, :]
        h = jnp.broadcast_to(h, (*h.shape[:-2], length, c.hidden)) + sinusoidal_encoding(length, c.hidden)
        h = nn.MultiHeadDotProductAttention(num_heads=HEADS, qkv_features=c.hidden)(h, h, mask=_attention_mask(mask))
        h = nn.RNN(nn.OptimizedLSTMCell(c.hidden))(h)
        free = self.param("log_var", nn.initializers.zeros, (c.width,))
        return nn.Dense(c.width)(h), jnp.logaddexp(free, 2 * jnp.log(MIN_RECON_STD))


class TrajectoryVAE(nn.Module):
    config: VAEConfig

    def setup(self):
        self.encoder = Encoder(self.config)
        self.decoder = Decoder(self.config)

    def __call__(self, x: jax.Array, mask: jax.Array, rng: jax.Array):
        """-> reconstruction mean (..., T, F) and log-variance (F,), latent mu and log-variance (..., latent)."""
        mu, log_var = self.encoder(x, mask)
        z = mu + jnp.exp(0.5 * log_var) * jax.random.normal(rng, mu.shape, mu.dtype)
        return *self.decoder(z, mask), mu, log_var

    def encode(self, x: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.encoder(x, mask)


@struct.dataclass
class VAEState:
    """Parameters, optimizer state and feature normalization: everything a saved VAE needs."""

    params: Any
    opt_state: Any
    normalizer: Normalizer


def _check(trajectories: jax.Array, mask: jax.Array) -> None:
    if trajectories.shape[-1] != TRAJECTORY_FEATURES:
        raise ValueError(
            f"trajectories have {trajectories.shape[-1]} features per point, the VAE expects {TRAJECTORY_FEATURES}"
        )
    if trajectories.shape[:-1] != mask.shape:
        raise ValueError(f"mask shape {mask.shape} does not match trajectories {trajectories.shape[:-1]}")


def optimizer(config: VAEConfig) -> optax.GradientTransformation:
    return optax.adam(config.learning_rate)


def init(rng: jax.Array, trajectories: jax.Array, mask: jax.Array, config: VAEConfig = VAEConfig()) -> VAEState:
    """Fresh parameters; normalization fitted to (a sample of) the given trajectories (N, T, F)."""
    _check(trajectories, mask)
    trajectories = select(trajectories, config)
    init_rng, sample_rng = jax.random.split(rng)
    params = TrajectoryVAE(config).init(init_rng, trajectories[:1], mask[:1], sample_rng)["params"]
    return VAEState(
        params=params, opt_state=optimizer(config).init(params), normalizer=Normalizer.fit(trajectories, mask)
    )


def encode(state: VAEState, trajectories: jax.Array, mask: jax.Array, config: VAEConfig = VAEConfig()):
    """Latent mean and log-variance (..., latent) of trajectories (..., T, F); no decoder runs."""
    _check(trajectories, mask)
    x = state.normalizer(select(trajectories, config))
    return TrajectoryVAE(config).apply({"params": state.params}, x, mask, method=TrajectoryVAE.encode)


def gaussian_nll(x: jax.Array, mean: jax.Array, log_var: jax.Array, mask: jax.Array) -> jax.Array:
    """-log N(x; mean, exp(log_var)) of x (..., T, F), summed over valid points and features -> (...,)."""
    point = 0.5 * ((x - mean) ** 2 * jnp.exp(-log_var) + log_var + jnp.log(2 * jnp.pi))
    return jnp.where(mask[..., None], point, 0.0).sum((-2, -1))


def kl_divergence(mu: jax.Array, log_var: jax.Array) -> jax.Array:
    """KL(N(mu, exp(log_var)) || N(0, 1)) summed over latents -> (...,)."""
    return -0.5 * jnp.sum(1 + log_var - mu**2 - jnp.exp(log_var), axis=-1)


def loss(params, normalizer: Normalizer, trajectories, mask, rng, config: VAEConfig = VAEConfig()):
    """Negative beta-ELBO in nats per trajectory, batch-averaged: Gaussian NLL + beta * KL.

    The parts: "reconstruction" (NLL) and "kl", per trajectory; for reading, "mse" per valid point
    and feature and "recon_std" (root mean of the learned variances), both in normalized units.
    """
    x = normalizer(select(trajectories, config))
    mean, recon_log_var, mu, log_var = TrajectoryVAE(config).apply({"params": params}, x, mask, rng)
    nll, kl = gaussian_nll(x, mean, recon_log_var, mask), kl_divergence(mu, log_var)
    valid = jnp.maximum(mask.sum() * x.shape[-1], 1)
    mse = jnp.where(mask[..., None], (mean - x) ** 2, 0.0).sum() / valid
    parts = {
        "reconstruction": nll.mean(),
        "kl": kl.mean(),
        "mse": mse,
        "recon_std": jnp.sqrt(jnp.exp(recon_log_var).mean()),
    }
    return jnp.mean(nll + config.beta * kl), parts


def update(state: VAEState, trajectories, mask, rng, config: VAEConfig = VAEConfig()):
    """One Adam step on a batch (N, T, F): pure and jittable, for fusing into a training step."""
    _check(trajectories, mask)
    (total, parts), grads = jax.value_and_grad(loss, has_aux=True)(
        state.params, state.normalizer, trajectories, mask, rng, config
    )
    updates, opt_state = optimizer(config).update(grads, state.opt_state, state.params)
    new = state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state)
    return new, {"loss": total, **parts}
