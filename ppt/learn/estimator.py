"""Telling a plane's design from its previous throws: the learned identification of ``identity=estimate``.

The VAE compresses each throw without knowing what matters for the next one, and SAC must then
learn, from rewards alone, to read a plane out of n latents. On the training planes the design is
known, so the identification can be learned by regression instead: an estimator maps the throws
of a history to the design's parameters (``ppt.learn.task.design_parameters``), and the agent's
state holds that estimate (the adaptation module of rapid motor adaptation, Kumar et al. 2021,
trained beside the agent rather than after it). With a squared-error loss the estimate tends to
the posterior mean of the parameters given the throws, so it is the prior's mean with no throw
and sharpens with each one.

A throw is read as a fixed-size digest: ``POINTS`` of its recorded points at equal record
intervals (after touchdown the last valid point held), normalized with statistics fitted when
the estimator is made, and the fraction of the record window it flew. The first point holds the
launch (its velocity and attitude), the rest what the plane made of it. The throws of a history
are pooled as a set (a per-throw network, a masked mean over the throws held, a network after),
so an estimate does not depend on the throws' order and exists for any number of them, none
included.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from ppt.learn.networks import MLP
from ppt.learn.vae import Normalizer

POINTS = 16  # recorded points per throw in its digest
# The widths of the per-throw network and of the network after the pooling, and Adam's rate: the
# identification probe's (docs/notebook/07, "What throws can tell"). Varied once: at 1e-4, learning
# from the replay then, the estimator memorized less but its agent missed more (07, the same page).
HIDDEN = (128, 128)
LEARNING_RATE = 1e-3


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """How the estimator (``HIDDEN`` wide, Adam at ``LEARNING_RATE``) practises: on a bank,
    ``throws`` throws of each of its planes with random actions, simulated once before training
    (``ppt.host.practice_source``). ``pretrain`` Adam steps come before the first training step
    and ``updates`` in each, every one on ``histories`` histories drawn from the bank, n of a
    plane's throws in a random order: many histories per plane for few flights (cheap on a CPU),
    though not the agent's launches.
    designs: the planes of the bank: 0, the training planes; more, that many drawn from the ranges
      for it alone (``ppt.host.practice_fleet``), never thrown by the agent. Telling unseen planes
      takes thousands: a thousand are learned as a lookup.
    """

    histories: int = 128
    updates: int = 1
    pretrain: int = 0
    designs: int = 0
    throws: int = 10

    def __post_init__(self):
        if self.histories < 1 or self.updates < 1 or self.pretrain < 0:
            raise ValueError(
                f"histories and updates must be >= 1 and pretrain >= 0, got {self.histories}, {self.updates}, {self.pretrain}"
            )
        if self.designs < 0 or self.throws < 1:
            raise ValueError(f"designs must be >= 0 and throws >= 1, got {self.designs}, {self.throws}")


def digest_indices(length: int, points: int) -> np.ndarray:
    """(points,) record indices at equal intervals from the first point to the last of ``length``."""
    return np.round(np.linspace(0, length - 1, points)).astype(np.int32)


def digest(trajectory: jax.Array, mask: jax.Array, normalizer: Normalizer, points: int) -> jax.Array:
    """(..., points * F + 1) of trajectories (..., T, F) with masks (..., T), a valid prefix each:
    the normalized points at ``digest_indices``, each index past the last valid point reading that
    point, and the valid fraction of the T points."""
    T = trajectory.shape[-2]
    valid = jnp.sum(mask, axis=-1)
    index = jnp.minimum(jnp.asarray(digest_indices(T, points)), jnp.maximum(valid - 1, 0)[..., None])
    picked = normalizer(jnp.take_along_axis(trajectory, index[..., None], axis=-2))
    flown = (valid / T)[..., None].astype(trajectory.dtype)
    width = picked.shape[-2] * picked.shape[-1]  # not -1: a history of no throw has no elements to infer it from
    return jnp.concatenate([picked.reshape(*picked.shape[:-2], width), flown], axis=-1)


class Estimator(nn.Module):
    """Digests (..., n, D) of n throws and which are held (..., n) -> parameters (..., P)."""

    hidden: tuple[int, ...]
    parameters: int

    @nn.compact
    def __call__(self, digests: jax.Array, held: jax.Array) -> jax.Array:
        h = nn.relu(MLP(self.hidden[:-1], self.hidden[-1], name="throw")(digests))
        w = held[..., None].astype(h.dtype)
        pooled = (h * w).sum(-2) / jnp.maximum(w.sum(-2), 1.0)
        count = w.sum(-2) / max(held.shape[-1], 1)
        return MLP(self.hidden, self.parameters, name="design")(jnp.concatenate([pooled, count], axis=-1))


@struct.dataclass
class EstimatorState:
    """Parameters, optimizer state and the digests' normalization."""

    params: Any
    opt_state: Any
    normalizer: Normalizer


def _module(parameters: int) -> Estimator:
    return Estimator(HIDDEN, parameters)


def _optimizer() -> optax.GradientTransformation:
    return optax.adam(LEARNING_RATE)


def init(rng: jax.Array, trajectories: jax.Array, mask: jax.Array, parameters: int) -> EstimatorState:
    """A fresh estimator of ``parameters`` numbers, its normalization fitted to (a sample of)
    trajectories (N, T, F) with masks (N, T)."""
    normalizer = Normalizer.fit(trajectories, mask)
    digests = digest(trajectories[:1, None], mask[:1, None], normalizer, POINTS)  # (1, 1, D)
    params = _module(parameters).init(rng, digests, jnp.ones((1, 1), bool))["params"]
    return EstimatorState(params=params, opt_state=_optimizer().init(params), normalizer=normalizer)


def _parameters(params) -> int:
    return jax.tree.leaves(params["design"])[-1].shape[-1]  # the last layer's kernel (H, P)


def _apply(params, normalizer, trajectory, mask, held) -> jax.Array:
    digests = digest(trajectory, mask, normalizer, POINTS)
    return _module(_parameters(params)).apply({"params": params}, digests, held)


def estimate(state: EstimatorState, trajectory, mask, held) -> jax.Array:
    """(..., P) the design parameters estimated from n throws (..., n, T, F) with masks
    (..., n, T), of which those where ``held`` (..., n) is True count."""
    return _apply(state.params, state.normalizer, trajectory, mask, held)


def loss(params, normalizer, trajectory, mask, held, target, weight) -> jax.Array:
    """The ``weight`` (N,)-weighted mean over histories of the squared error, averaged over the P
    parameters, of the estimates from throws (N, n, T, F) against the true parameters (N, P)."""
    error = jnp.mean((_apply(params, normalizer, trajectory, mask, held) - target) ** 2, axis=-1)
    return jnp.sum(error * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def update(state: EstimatorState, trajectory, mask, held, target, weight):
    """One Adam step on a batch of histories (see ``loss``): pure, for a training step's scan."""
    value, grads = jax.value_and_grad(loss)(state.params, state.normalizer, trajectory, mask, held, target, weight)
    updates, opt_state = _optimizer().update(grads, state.opt_state, state.params)
    return state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state), {"loss": value}
