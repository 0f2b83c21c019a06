"""The launch refined through the simulator, on the plane the state estimates, corrected by the plane's own throws.

The critics' refinement (``sac.refine_to_zero_outcome``) reads a learned model of the miss. The
simulator is the world's own model: given a design it predicts a launch's path. The agent does not
know its plane, but its state holds an estimate of the design (``identity`` with ``estimate``,
fitted to the previous throws by ``residual.fitted_states``). This stage builds that estimated
plane in JAX (``ppt.sim.design_model``), corrects its predictions by the episode's previous throws
(their true paths against the estimated plane's paths of the same launches, both turned to the
launch's heading and weighted by closeness in pitch and speed: ``residual.weighted_residual``, as
the critics' correction does), and takes damped Gauss-Newton steps on the launch towards a zero
corrected miss, the Jacobian by forward mode through the flight (three tangents, pitch, yaw and
speed: the flight is a ``while_loop``, which reverse mode cannot go through).

No design of the evaluated planes reaches it: the fleet it flies holds the state's estimates, on
the physics (ground, air, fluid coefficients) that every plane shares, read from ``template``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from ppt.learn import relabel, residual, task
from ppt.learn.config import TrainConfig
from ppt.learn.sac import gauss_newton_step
from ppt.sim.design_model import design_fleet
from ppt.sim.model import Fleet
from ppt.sim.throw import Launch, recorded_launch, throw

# The longest step of a launch (action units, 2 across the bounds): the estimated plane is right
# near the previous throws, less so far from them.
MAX_STEP = 0.05


def estimated_fleet(obs: jax.Array, template: Fleet, config: TrainConfig) -> Fleet:
    """A fleet of N designs, one per state (N, O): the design its plane part (``task.design_slice``)
    estimates, clipped to the ranges' box (``task.parameter_box``), on ``template``'s shared physics."""
    low, high = task.parameter_box(config.ranges)
    theta = jnp.clip(obs[:, task.design_slice(config.ranges)], low, high)
    return design_fleet(task.parameters_to_vertices(theta, config.ranges), template)


def _held_launch(previous: residual.Previous, launch: jax.Array) -> Launch:
    """(N n) launches of the previous throws; an empty slot's is a plain throw from the launch
    points (N, 3), so that nothing it flies is undefined (its weight is zero)."""
    N, n = previous.available.shape
    held = recorded_launch(previous.trajectory)
    ok = previous.available[..., None]
    plain_velocity = jnp.asarray([0.0, 5.0, 0.0], held.velocity.dtype)
    plain_quat = jnp.asarray([1.0, 0.0, 0.0, 0.0], held.quat.dtype)
    return Launch(
        position=jnp.where(ok, held.position, launch[:, None]).reshape(N * n, 3),
        quat=jnp.where(ok, held.quat, plain_quat).reshape(N * n, 4),
        velocity=jnp.where(ok, held.velocity, plain_velocity).reshape(N * n, 3),
    )


def simulated_previous(
    fleet: Fleet, previous: residual.Previous, launch: jax.Array, target: jax.Array, config: TrainConfig
) -> residual.Previous:
    """The previous throws (N, n) as the estimated planes of ``fleet`` (N designs) fly their launches."""
    N, n = previous.available.shape
    flown = throw(
        fleet.take(jnp.repeat(jnp.arange(N), n)), _held_launch(previous, launch),
        jnp.repeat(target, n, axis=0), config.flight,
    )  # fmt: skip
    trajectory = flown.trajectory.reshape(N, n, *flown.trajectory.shape[1:])
    return previous._replace(trajectory=jnp.nan_to_num(trajectory), mask=flown.mask.reshape(N, n, -1))


def predicted_miss(fleet: Fleet, action: jax.Array, launch: jax.Array, target: jax.Array, config: TrainConfig):
    """(N, 3) the miss vectors (``task.miss_vectors`` in ``config.action_frame``) of actions (N, A)
    flown by the N planes of ``fleet``."""
    flight = relabel.fly(fleet, jnp.arange(action.shape[0]), action, launch, target, config)
    miss = task.miss_vectors(flight.trajectory[..., :3], flight.mask, launch, target, config.action_frame)
    return jnp.where(flight.diverged[:, None], jnp.nan, miss)


def simulated_correction(
    fleet: Fleet, previous: residual.Previous, launch: jax.Array, target: jax.Array, config: TrainConfig
) -> Callable[[jax.Array], jax.Array]:
    """Actions (N, A) -> (N, K): the residuals of the estimated planes of ``fleet`` (N designs) for
    the previous throws, their true paths' misses against the planes' own paths of the same
    launches, both turned to each action's heading (``residual.at_heading``), weighted by
    ``config.planner.residual_width`` in pitch and speed (``residual.weighted_residual``)."""
    simulated = simulated_previous(fleet, previous, launch, target, config)

    def correction(action: jax.Array) -> jax.Array:
        tried, actual = residual.at_heading(previous, action, launch, target, config)
        _, predicted = residual.at_heading(simulated, action, launch, target, config)
        return residual.weighted_residual(
            action, tried, actual, predicted, previous.available, config.planner.residual_width
        )

    return correction


def refine_in_simulator(
    obs: jax.Array,
    action: jax.Array,
    previous: residual.Previous,
    launch: jax.Array,
    target: jax.Array,
    template: Fleet,
    config: TrainConfig,
) -> jax.Array:
    """Actions (N, A) moved by ``config.planner.simulate_steps`` damped Gauss-Newton steps towards a
    zero miss of the planes that states (N, O) estimate, each prediction corrected by the previous
    throws' residuals (``planner.residual_width``), from launch points at targets (N, 3)."""
    fleet = estimated_fleet(obs, template, config)
    width = config.planner.residual_width
    correction = simulated_correction(fleet, previous, launch, target, config) if width else None

    def miss(a):
        return predicted_miss(fleet, a, launch, target, config)

    tangents = jnp.broadcast_to(
        jnp.eye(action.shape[-1], dtype=action.dtype)[:, None], (action.shape[-1], *action.shape)
    )

    def step(a, _):
        m, J = jax.vmap(lambda t: jax.jvp(miss, (a,), (t,)), out_axes=(None, -1))(tangents)  # (N, K), (N, K, A)
        if correction is not None:
            m = m + jax.lax.stop_gradient(correction(a))
        return gauss_newton_step(a, J, m, MAX_STEP), None

    return jax.lax.scan(step, action, None, length=config.planner.simulate_steps)[0]
