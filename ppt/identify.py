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
- Levenberg-Marquardt steps (Gauss-Newton with an adaptive damping, a step kept only where the
  objective falls), theta clipped to the ranges (and the folds' asymmetry) after each, from
  ``starts`` starting designs: the prior's mean and draws from the prior. The start whose fit ends
  lowest wins.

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

from ppt.learn.task import design_parameters, free_coordinates
from ppt.sim.design_model import design_fleet
from ppt.sim.model import Fleet
from ppt.sim.plane import DesignRanges, PaperSpec, project_mass_points, sample_designs
from ppt.sim.throw import FlightConfig, Launch, throw

OBSERVATIONS = ("path", "landing")


@dataclasses.dataclass(frozen=True)
class IdentifyConfig:
    """How hard and on what the fit works.

    starts: starting designs (the prior's mean, then ``starts - 1`` draws of the prior).
    steps: Levenberg-Marquardt steps per start (each one batched throw of (P + 1) n flights, and one
      more for the start).
    noise: metres, the recorded positions' assumed standard deviation per coordinate: the scale
      of the data term beside the prior's.
    prior_weight: the prior term's weight (1: the Gaussian prior of the ranges' draws).
    observe: ``path`` (every recorded point) or ``landing`` (each throw's landing point only).
    damping: the initial Marquardt damping, relative to the normal matrix's diagonal.
    prior_samples: designs drawn to estimate the prior's mean and covariance.
    """

    starts: int = 4
    steps: int = 8
    noise: float = 0.01
    prior_weight: float = 1.0
    observe: str = "path"
    damping: float = 1e-2
    prior_samples: int = 4096

    def __post_init__(self):
        if self.starts < 1 or self.steps < 0 or self.prior_samples < 2:
            raise ValueError("starts must be >= 1, steps >= 0 and prior_samples >= 2")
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


def launch_of(trajectory: jax.Array) -> Launch:
    """The launch of recorded trajectories (..., T, 10): their first point holds its position,
    velocity and attitude exactly (a launch has no spin)."""
    first = trajectory[..., 0, :]
    return Launch(position=first[..., :3], quat=first[..., 6:10], velocity=first[..., 3:6])


def last_valid(points: jax.Array, mask: jax.Array) -> jax.Array:
    """(..., 3) the last valid point of paths (..., T, 3) with masks (..., T) (a prefix)."""
    index = jnp.maximum(jnp.sum(mask, axis=-1) - 1, 0)
    return jnp.take_along_axis(points, index[..., None, None], axis=-2)[..., 0, :]


def throws_from_replay(trajectory: jax.Array, mask: jax.Array, available: jax.Array) -> Throws:
    """``Throws`` from what the replay stores per throw: trajectories (N, n, T, 10), masks (N, n, T)
    and which throws exist (N, n); the landing is the last valid point (the touchdown's step)."""
    points = trajectory[..., :3]
    return Throws(launch_of(trajectory), points, mask, last_valid(points, mask), available)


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
    free, _, half = free_coordinates(ranges)
    margin = (ranges.asymmetry / half[free]) if ranges.mode == "folded" else np.zeros(int(free.sum()))
    dtype = jnp.float64 if jax.config.x64_enabled else jnp.float32
    as_jax = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return Prior(mean=as_jax(mean), chol=as_jax(chol), low=as_jax(-1 - margin), high=as_jax(1 + margin))


def parameters_to_vertices(theta: jax.Array, ranges: DesignRanges) -> jax.Array:
    """Designs' vertices (..., 10, 3) of parameters (..., P) in half-widths: the inverse of
    ``design_parameters`` (coordinates the ranges do not draw at their midpoints, M and M' on the wing)."""
    free, mid, half = free_coordinates(ranges)
    dtype = theta.dtype
    base = jnp.broadcast_to(jnp.asarray(mid, dtype), (*theta.shape[:-1], *mid.shape))
    rows, cols = np.nonzero(free)
    vertices = base.at[..., rows, cols].add(theta * jnp.asarray(half[rows, cols], dtype))
    return project_mass_points(vertices)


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


def _fly_plane(template: Fleet, vertices: jax.Array, launch: Launch, flight: FlightConfig, paper: PaperSpec):
    """One plane (10, 3) thrown with its n launches (n, ...)."""
    n = launch.position.shape[0]
    fleet = design_fleet(vertices[None], template, paper).take(jnp.zeros(n, jnp.int32))
    return throw(fleet, launch, jnp.zeros((n, 3), vertices.dtype), flight)


def _data_residuals(theta, throws_one: Throws, template, ranges, flight, config: IdentifyConfig, paper):
    """The scaled mismatch (R,) of one plane's parameters (P,) and its n throws; zero where unobserved."""
    flown = _fly_plane(template, parameters_to_vertices(theta, ranges), throws_one.launch, flight, paper)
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


def _fit_one(z0, throws_one: Throws, prior: Prior, template, ranges, flight, config: IdentifyConfig, paper):
    """Levenberg-Marquardt from whitened parameters z0 (P,): (z, objective, data part)."""
    P = z0.shape[0]
    w = config.prior_weight
    theta_of = lambda z: prior.mean + prior.chol @ z  # noqa: E731
    data = functools.partial(
        _data_residuals, throws_one=throws_one, template=template, ranges=ranges, flight=flight, config=config,
        paper=paper,
    )  # fmt: skip
    residual_of_z = lambda z: data(theta_of(z))  # noqa: E731
    basis = jnp.eye(P, dtype=z0.dtype)

    def evaluate(z):
        r, J = jax.vmap(lambda t: jax.jvp(residual_of_z, (z,), (t,)), out_axes=(None, 1))(basis)  # (R,), (R, P)
        r, J = jnp.nan_to_num(r, nan=1e6), jnp.nan_to_num(J)  # a diverged throw: far off, no direction
        f_data = jnp.sum(r * r)
        return f_data + w * jnp.sum(z * z), f_data, J.T @ J + w * jnp.eye(P, dtype=z.dtype), J.T @ r + w * z

    def clip(z):
        theta = jnp.clip(theta_of(z), prior.low, prior.high)
        return jax.scipy.linalg.solve_triangular(prior.chol, theta - prior.mean, lower=True)

    def step(carry, _):
        # Evaluate the proposal; keep it where the objective fell (the first, z0, always), then
        # propose the next from the point kept: one evaluation per iteration.
        z, f, f_data, H, g, lam, z_try = carry
        f_try, fd_try, H_try, g_try = evaluate(z_try)
        better = f_try < f
        pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        lam = jnp.where(jnp.isfinite(f), jnp.clip(jnp.where(better, lam / 3, lam * 4), 1e-6, 1e6), lam)
        z, f, f_data, H, g = pick(z_try, z), pick(f_try, f), pick(fd_try, f_data), pick(H_try, H), pick(g_try, g)
        delta = -jnp.linalg.solve(H + lam * jnp.diag(jnp.diag(H)), g[:, None])[:, 0]
        return (z, f, f_data, H, g, lam, clip(z + delta)), None

    z0 = clip(z0)
    inf = jnp.asarray(jnp.inf, z0.dtype)
    eye = jnp.eye(P, dtype=z0.dtype)
    init = (z0, inf, inf, eye, jnp.zeros_like(z0), jnp.asarray(config.damping, z0.dtype), z0)
    (z, f, f_data, *_), _ = jax.lax.scan(step, init, None, length=config.steps + 1)
    return z, f, f_data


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
    z0 = jnp.zeros((N, 1, prior.mean.shape[0]), dtype)
    if S > 1:
        draws = design_parameters(sample_designs(rng, N * (S - 1), ranges).vertices, ranges).astype(dtype)
        z_draws = jax.scipy.linalg.solve_triangular(prior.chol, (draws - prior.mean).T, lower=True).T
        z0 = jnp.concatenate([z0, z_draws.reshape(N, S - 1, -1)], axis=1)
    fit = functools.partial(
        _fit_one, prior=prior, template=template, ranges=ranges, flight=flight, config=config, paper=paper
    )
    per_start = jax.vmap(lambda z, t: jax.vmap(lambda zs: fit(zs, t))(z))
    z, f, f_data = per_start(z0, throws)  # (N, S, P), (N, S), (N, S)
    f = jnp.where(jnp.isfinite(f), f, jnp.inf)
    best = jnp.argmin(f, axis=1)
    take = lambda x: jnp.take_along_axis(x, best.reshape(N, 1, *([1] * (x.ndim - 2))), axis=1)[:, 0]  # noqa: E731
    z_best, f_data_best = take(z), take(f_data)
    theta = prior.mean + z_best @ prior.chol.T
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
