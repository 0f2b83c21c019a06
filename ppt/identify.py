"""A plane's design fitted to its previous throws, by Gauss-Newton through the simulator.

What a controls engineer would do with a plane's n recorded paths: find the design, within
``DesignRanges``, whose simulated throws of the same launches fly those paths. The simulator is
JAX and the design-to-model path is too (``ppt.sim.design_model``), so the paths' mismatch is
differentiable in the design. The flight is a ``while_loop`` (reverse mode cannot go through it),
and the design has few numbers (P = 16 free vertex coordinates for the default ranges), so the
Jacobian comes by forward mode: one ``jvp`` per parameter, all in one batched throw.

The fit, per plane (``identify``, jitted and batched over planes with ``vmap``):

- parameters: the design's free coordinates in half-widths (``ppt.learn.task.design_parameters``),
  whitened by the prior: theta = mean + L z, with the mean and covariance (L its Cholesky factor)
  of designs drawn from the ranges (``design_prior``). Folded designs are nearly symmetric, so the
  prior holds that too: a left/right pair moves together and its asymmetry costs what it is worth.
- objective: sum over the recorded points of |predicted - recorded|^2 / noise^2, plus
  ``prior_weight`` |z|^2 (a Gaussian prior: with ``prior_weight=1`` and the recording's true noise,
  the MAP design). ``observe="landing"`` keeps only each throw's landing point.
- Levenberg-Marquardt steps (Gauss-Newton with an adaptive damping), each tried at a few lengths
  along its path clipped to the ranges (and the folds' asymmetry), the best kept where the
  objective falls; from ``starts`` starting designs: the prior's mean and draws from the prior.
  The start whose fit ends lowest wins.
- continuation over the paths' length (``horizons``): the fit first matches each path's first
  eighth, then longer prefixes, the whole path last, each stage from the last one's design. A 6 s
  path that banks and turns is far from linear in the design, and a fit of the whole path from the
  prior's mean stops in a wrong basin (docs/identification.md); its first second is nearly linear,
  and each longer prefix starts close to its own optimum. A prefix is flown only as long as it
  lasts (``throw``'s ``stop``).

It returns the fitted design (vertices and parameters) and the fit's residual: the RMS distance,
metres, between the fitted plane's paths and the recorded ones over the recorded points.
With no throw available the fit is the prior's mean, residual zero.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ppt.learn.task import design_parameters, parameter_box, parameters_to_vertices
from ppt.sim.design_model import design_fleet
from ppt.sim.model import Fleet
from ppt.sim.plane import DesignRanges, PaperSpec, sample_designs
from ppt.sim.throw import FlightConfig, Launch, recorded_launch, throw

OBSERVATIONS = ("path", "landing")


@dataclasses.dataclass(frozen=True)
class IdentifyConfig:
    """How hard and on what the fit works.

    starts: starting designs (the prior's mean, then ``starts - 1`` draws of the prior).
    steps: Levenberg-Marquardt steps per start and stage (each a batched throw of (P + 1 + 4) n
      flights: the Jacobian's and the four step lengths'; and n more for the stage's start).
    noise: metres, the recorded positions' assumed standard deviation per coordinate: the scale
      of the data term beside the prior's.
    prior_weight: the prior term's weight (1: the Gaussian prior of the ranges' draws).
    observe: ``path`` (every recorded point) or ``landing`` (each throw's landing point only).
    damping: the initial Marquardt damping, relative to the normal matrix's diagonal.
    prior_samples: designs drawn to estimate the prior's mean and covariance.
    horizons: the share of each recorded path fitted in each stage of the continuation, increasing
      to 1 (the whole path); ``steps`` steps each. ``observe="landing"`` fits whole flights only.
    """

    starts: int = 4
    steps: int = 8
    noise: float = 0.01
    prior_weight: float = 1.0
    observe: str = "path"
    damping: float = 1e-2
    prior_samples: int = 4096
    horizons: tuple[float, ...] = (0.125, 0.25, 0.375, 0.5, 0.75, 1.0)

    def __post_init__(self):
        if self.starts < 1 or self.steps < 0 or self.prior_samples < 2:
            raise ValueError("starts must be >= 1, steps >= 0 and prior_samples >= 2")
        h = tuple(self.horizons)
        if not h or h[-1] != 1.0 or any(not a < b for a, b in zip((0.0, *h), h)):
            raise ValueError(f"horizons must increase within (0, 1] and end at 1, got {self.horizons}")
        if not (self.noise > 0 and self.prior_weight >= 0 and self.damping > 0):
            raise ValueError("noise and damping must be > 0, prior_weight >= 0")
        if self.observe not in OBSERVATIONS:
            raise ValueError(f"observe must be one of {OBSERVATIONS}, got {self.observe!r}")


@struct.dataclass
class Throws:
    """n previous throws of each of N planes: the launches that made them and what was recorded.

    launch: ``Launch`` with fields (N, n, ...); points (N, n, T, 3) the recorded positions, mask
    (N, n, T) where they are valid; landing (N, n, 3) where each came down; available (N, n) the
    throws that exist (an episode's history fills up throw by throw).
    """

    launch: Launch
    points: jax.Array
    mask: jax.Array
    landing: jax.Array
    available: jax.Array

    @property
    def count(self) -> int:
        return int(self.available.shape[1])


def last_valid(points: jax.Array, mask: jax.Array) -> jax.Array:
    """(..., 3) the last valid point of paths (..., T, 3) with masks (..., T) (a prefix)."""
    index = jnp.maximum(jnp.sum(mask, axis=-1) - 1, 0)
    return jnp.take_along_axis(points, index[..., None, None], axis=-2)[..., 0, :]


def throws_from_replay(trajectory: jax.Array, mask: jax.Array, available: jax.Array) -> Throws:
    """``Throws`` from what the replay stores per throw: trajectories (N, n, T, 10), masks (N, n, T)
    and which throws exist (N, n); the landing is the last valid point (the touchdown's step)."""
    points = trajectory[..., :3]
    return Throws(recorded_launch(trajectory), points, mask, last_valid(points, mask), available)


def throws_from_flights(launch: Launch, flight, available: jax.Array) -> Throws:
    """``Throws`` of ``ppt.sim.throw.Flight`` fields (N, n, ...) of launches (N, n, ...): the
    landing is the flight's interpolated touchdown point."""
    return Throws(launch, flight.trajectory[..., :3], flight.mask, flight.landing_position, available)


@struct.dataclass
class Prior:
    """The ranges' designs as a Gaussian over their parameters (P,), half-widths, and the box the fit keeps to."""

    mean: jax.Array  # (P,)
    chol: jax.Array  # (P, P) lower Cholesky factor of the covariance
    low: jax.Array  # (P,) the ranges' bounds in half-widths, the folds' asymmetry included
    high: jax.Array  # (P,)


def design_prior(ranges: DesignRanges, samples: int = 4096, rng: jax.Array | None = None) -> Prior:
    """The mean and covariance of ``samples`` draws of ``ranges`` (``sample_designs``) and their box."""
    rng = jax.random.key(0) if rng is None else rng
    theta = np.asarray(design_parameters(sample_designs(rng, samples, ranges).vertices, ranges), np.float64)
    mean, cov = theta.mean(axis=0), np.cov(theta, rowvar=False)
    chol = np.linalg.cholesky(cov + 1e-9 * np.eye(len(mean)))
    low, high = parameter_box(ranges)
    dtype = jnp.float64 if jax.config.x64_enabled else jnp.float32
    as_jax = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return Prior(mean=as_jax(mean), chol=as_jax(chol), low=as_jax(low), high=as_jax(high))


@struct.dataclass
class Identified:
    """The fit of N planes: vertices (N, 10, 3), parameters (N, P) half-widths, residual (N,) the RMS
    mismatch (metres) of the fitted plane's recorded points, objective (N,) the fit's objective, and
    start_objective (N, S) each start's."""

    vertices: jax.Array
    parameters: jax.Array
    residual: jax.Array
    objective: jax.Array
    start_objective: jax.Array


def _fly_plane(template: Fleet, vertices: jax.Array, launch: Launch, flight: FlightConfig, paper: PaperSpec, stop=None):
    """One plane (10, 3) thrown with its n launches (n, ...), its paths' first ``stop`` points."""
    n = launch.position.shape[0]
    fleet = design_fleet(vertices[None], template, paper).take(jnp.zeros(n, jnp.int32))
    return throw(fleet, launch, jnp.zeros((n, 3), vertices.dtype), flight, stop=stop)


def _data_residuals(theta, throws_one: Throws, template, ranges, flight, config: IdentifyConfig, paper, stop=None):
    """The scaled mismatch (R,) of one plane's parameters (P,) and its n throws (their first
    ``stop`` points); zero where unobserved."""
    flown = _fly_plane(template, parameters_to_vertices(theta, ranges), throws_one.launch, flight, paper, stop)
    if config.observe == "landing":
        off = (flown.landing_position - throws_one.landing) * throws_one.available[:, None]
    else:
        seen = throws_one.mask & throws_one.available[:, None]
        off = jnp.where(seen[..., None], flown.trajectory[..., :3] - throws_one.points, 0.0)
    return off.reshape(-1) / config.noise


def _observed_count(throws_one: Throws, config: IdentifyConfig) -> jax.Array:
    if config.observe == "landing":
        return 3 * jnp.sum(throws_one.available)
    return 3 * jnp.sum(throws_one.mask & throws_one.available[:, None])


STEP_LENGTHS = (1.0, 0.5, 0.25, 0.125)  # of each Levenberg-Marquardt step, tried along its path clipped to the box


def _whiten(theta: jax.Array, prior: Prior) -> jax.Array:
    """z (..., P) with theta = mean + L z: the prior's standard normal coordinates."""
    return jax.scipy.linalg.solve_triangular(prior.chol, (theta - prior.mean)[..., None], lower=True)[..., 0]


def _fit_one(z0, throws_one: Throws, prior: Prior, template, ranges, flight, config: IdentifyConfig, paper, stop=None):
    """Levenberg-Marquardt from whitened parameters z0 (P,): (z, objective, data part).

    Each step is tried at the lengths ``STEP_LENGTHS`` along its path clipped to the box (the
    objective alone, no Jacobian) and the best is kept if the objective falls. A full step clipped,
    the first version, threw good steps away: from a design near a bound a Gauss-Newton step
    leaves the box, and its clip, through the prior's correlations, can land far from it
    (docs/identification.md); a shorter step stays in."""
    P = z0.shape[0]
    w = config.prior_weight
    data = functools.partial(
        _data_residuals, throws_one=throws_one, template=template, ranges=ranges, flight=flight, config=config,
        paper=paper, stop=stop,
    )  # fmt: skip
    residual_of_z = lambda z: data(prior.mean + prior.chol @ z)  # noqa: E731
    basis = jnp.eye(P, dtype=z0.dtype)
    lengths = jnp.asarray(STEP_LENGTHS, z0.dtype)

    def objective(z):
        r = jnp.nan_to_num(residual_of_z(z), nan=1e6)  # a diverged throw: far off
        f_data = jnp.sum(r * r)
        return f_data + w * jnp.sum(z * z), f_data

    def linearise(z):
        r, J = jax.vmap(lambda t: jax.jvp(residual_of_z, (z,), (t,)), out_axes=(None, 1))(basis)  # (R,), (R, P)
        r, J = jnp.nan_to_num(r, nan=1e6), jnp.nan_to_num(J)  # no direction out of a diverged throw
        return J.T @ J + w * jnp.eye(P, dtype=z.dtype), J.T @ r + w * z

    def clip(z):
        return _whiten(jnp.clip(prior.mean + prior.chol @ z, prior.low, prior.high), prior)

    def step(carry, _):
        z, f, f_data, lam = carry
        H, g = linearise(z)
        delta = -jnp.linalg.solve(H + lam * jnp.diag(jnp.diag(H)), g[:, None])[:, 0]
        tries = jax.vmap(lambda a: clip(z + a * delta))(lengths)  # (L, P)
        f_try, fd_try = jax.vmap(objective)(tries)
        best = jnp.argmin(f_try)
        better = f_try[best] < f
        lam = jnp.clip(jnp.where(better, lam / 3, lam * 4), 1e-6, 1e6)
        pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        return (pick(tries[best], z), pick(f_try[best], f), pick(fd_try[best], f_data), lam), None

    z0 = clip(z0)
    f0, fd0 = objective(z0)
    init = (z0, f0, fd0, jnp.asarray(config.damping, z0.dtype))
    (z, f, f_data, _), _ = jax.lax.scan(step, init, None, length=config.steps)
    return z, f, f_data


def stage_points(points: int, config: IdentifyConfig) -> tuple[int, ...]:
    """The continuation's stages: how many of each path's ``points`` recorded points each fits (the
    whole paths alone where only landings are observed)."""
    if config.observe == "landing":
        return (points,)
    return tuple(sorted({max(2, round(h * points)) for h in config.horizons}))


def identify(
    template: Fleet,
    throws: Throws,
    ranges: DesignRanges,
    prior: Prior,
    flight: FlightConfig,
    config: IdentifyConfig,
    rng: jax.Array,
    paper: PaperSpec = PaperSpec(),
) -> Identified:
    """Fit each of N planes' designs to its n throws (``Throws`` fields (N, n, ...)), flown as
    ``flight`` says (the recording's ``FlightConfig``), from ``config.starts`` starts drawn with
    ``rng``. ``template``: ``ppt.sim.design_model.template_fleet`` of the physics the throws were
    flown in (``paper`` its ``PhysicsConfig.paper``); ``prior``: ``design_prior(ranges)``. Pure,
    jittable with ``ranges``, ``flight``, ``config`` and ``paper`` static."""
    N = throws.available.shape[0]
    S = config.starts
    dtype = prior.mean.dtype
    z = jnp.zeros((N, 1, prior.mean.shape[0]), dtype)
    if S > 1:
        draws = design_parameters(sample_designs(rng, N * (S - 1), ranges).vertices, ranges).astype(dtype)
        z = jnp.concatenate([z, _whiten(draws, prior).reshape(N, S - 1, -1)], axis=1)  # (N, S, P)
    T = throws.points.shape[-2]

    def stage(z, stop):  # one program for every stage: the prefix's length is traced
        cut = throws.replace(mask=throws.mask & (jnp.arange(T) < stop))
        fit = functools.partial(
            _fit_one, prior=prior, template=template, ranges=ranges, flight=flight, config=config, paper=paper,
            stop=stop,
        )  # fmt: skip
        z, f, f_data = jax.vmap(lambda z, t: jax.vmap(lambda zs: fit(zs, t))(z))(z, cut)
        return z, (f, f_data)

    z, (f, f_data) = jax.lax.scan(stage, z, jnp.asarray(stage_points(T, config), jnp.int32))
    f, f_data = f[-1], f_data[-1]
    f = jnp.where(jnp.isfinite(f), f, jnp.inf)
    best = jnp.argmin(f, axis=1)
    take = lambda x: jnp.take_along_axis(x, best.reshape(N, 1, *([1] * (x.ndim - 2))), axis=1)[:, 0]  # noqa: E731
    theta, f_data_best = prior.mean + take(z) @ prior.chol.T, take(f_data)
    count = jax.vmap(lambda t: _observed_count(t, config))(throws)
    residual = jnp.sqrt(f_data_best * config.noise**2 / jnp.maximum(count / 3, 1))  # RMS point distance, metres
    return Identified(
        vertices=parameters_to_vertices(theta, ranges),
        parameters=theta,
        residual=jnp.where(count > 0, residual, 0.0),
        objective=take(f),
        start_objective=f,
    )


def predicted_landings(
    template: Fleet, vertices: jax.Array, launch: Launch, flight: FlightConfig, paper: PaperSpec = PaperSpec()
) -> jax.Array:
    """(N, m, 3) where planes (N, 10, 3) land from launches (N, m, ...): what an outcome depends on."""
    return jax.vmap(lambda v, lau: _fly_plane(template, v, lau, flight, paper).landing_position)(vertices, launch)


def identifier(ranges: DesignRanges, flight: FlightConfig, config: IdentifyConfig, paper: PaperSpec = PaperSpec()):
    """``identify`` jitted for one setting: a function of (template, throws, prior, rng)."""
    return jax.jit(
        lambda template, throws, prior, rng: identify(template, throws, ranges, prior, flight, config, rng, paper)
    )
