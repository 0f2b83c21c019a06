"""Evaluation: each plane thrown n + 1 times from an empty history, through the same replay and
history code as training, so what the agent sees at throw t is built the same way in both. Each
throw is the deterministic policy's, planned at test time (``planned_action``: the plane fitted to
the episode's previous throws, the action corrected by them and refined on the miss critic, as
the config says).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ppt.learn import observation, relabel, residual, sac, task, updates
from ppt.learn import replay as rb
from ppt.learn.config import TrainConfig
from ppt.sim.model import Fleet
from ppt.sim.throw import Flight


@struct.dataclass
class EvalTasks:
    """What an evaluation throws: E episodes of T = n + 1 throws, one design per episode."""

    design: jax.Array  # (E,) int32 index into the evaluated fleet
    launch: jax.Array  # (T, E, 3)
    target: jax.Array  # (T, E, 3)


def evaluation_tasks(config: TrainConfig, num_designs: int, rng: jax.Array) -> EvalTasks:
    """The episodes an evaluation throws: ``evaluation.episodes`` over the designs in turn, each of
    ``history + 1`` throws at fresh targets. A fleet of more than ``evaluation.designs`` designs (a
    large training pool) is evaluated on its first ``evaluation.designs``. Deterministic in ``rng``; the
    best-launch search (``ppt.oracle``) scores exactly these."""
    count = min(num_designs, config.evaluation.designs)
    design = jnp.tile(jnp.arange(count, dtype=jnp.int32), config.evaluation.episodes // count)
    E = design.shape[0]

    def draw(key):
        l_rng, t_rng = jax.random.split(key)
        return task.sample_launches(l_rng, E, config.task), task.sample_targets(t_rng, E, config.task)

    launch, target = jax.vmap(draw)(jax.random.split(rng, config.history + 1))
    return EvalTasks(design=design, launch=launch, target=target)


def planned_action(
    agent: sac.SACState, obs: jax.Array, previous: residual.Previous, launch, target, config: TrainConfig
) -> tuple[jax.Array, jax.Array]:
    """The deterministic policy's action (E, 3) for one throw of each episode and the state (E,
    ``obs_dim``) it acts on: the action on ``obs``; where ``config.planner.fit_steps`` says so, the
    action on the state whose plane is fitted to the episode's ``previous`` throws; where
    ``planner.refine_steps`` does, that action refined on the miss critic (corrected by the previous
    throws where ``planner.residual_width`` does). Launch points and targets (E, 3)."""
    planner = config.planner
    action = sac.act(agent, obs, None, config.sac)
    if planner.fit_steps:
        obs = residual.fitted_states(agent, obs, previous, launch, target, action, config)
        action = sac.act(agent, obs, None, config.sac)
    if planner.refine_steps:
        correct = residual.correction(agent, obs, previous, launch, target, config) if planner.residual_width else None
        action = sac.refine_to_zero_outcome(agent, obs, action, config.sac, planner.refine_steps, correction=correct)
    return action, obs


def evaluation_flights(
    state: updates.TrainState, fleet: Fleet, tasks: EvalTasks, config: TrainConfig
) -> tuple[jax.Array, Flight, jax.Array]:
    """The deterministic policy's rewards (T, E), flights (T, E, ...) and the states it acted on
    (T, E, ``obs_dim``) on ``tasks``, its actions refined on the miss critic where
    ``config.planner.refine_steps`` says so (and corrected by the episode's previous throws where
    ``planner.residual_width`` does), on states whose plane is first fitted to those throws where
    ``planner.fit_steps`` says so; the history of each episode starts empty and fills throw by
    throw, through a replay of its own."""
    E, throws, n = tasks.design.shape[0], config.history + 1, config.history
    replay = updates.new_replay(E * throws, config)
    history = jnp.full((E, n), rb.MISSING, jnp.int32)

    def one_throw(carry, launch_target):
        replay, history = carry
        launch, target = launch_target
        features = task.task_features(launch, target)
        state_features = observation.state_task(fleet, tasks.design, launch, target, config)
        previous = residual.previous_throws(replay, history)
        obs = observation.observe(state.vae, state.estimator, state_features, *previous[:3], config)
        action, obs = planned_action(state.sac, obs, previous, launch, target, config)
        flight = relabel.fly(fleet, tasks.design, action, launch, target, config)
        reward = task.reward(flight, features)
        done = jnp.zeros(E, bool)
        replay, ids = rb.add(
            replay, state_features, state_features, action, reward, done, history, flight.trajectory, flight.mask
        )
        return (replay, rb.shift_in(history, ids)), (reward, flight, obs)

    return jax.lax.scan(one_throw, (replay, history), (tasks.launch, tasks.target))[1]


def evaluate(state: updates.TrainState, fleet: Fleet, rng: jax.Array, config: TrainConfig) -> jax.Array:
    """Deterministic-policy rewards (E, n + 1) on the episodes of ``evaluation_tasks``."""
    rewards, _, _ = evaluation_flights(state, fleet, evaluation_tasks(config, fleet.num_designs, rng), config)
    return rewards.T


def evaluate_estimates(
    state: updates.TrainState, fleet: Fleet, rng: jax.Array, config: TrainConfig
) -> tuple[jax.Array, jax.Array]:
    """``evaluate``'s rewards (E, n + 1) and, from the same flights, the squared error per parameter
    of the design estimate in each throw's state against the design (E, n + 1), with
    ``identity=estimate``. On unseen planes against training planes, it says whether the
    estimator learned to tell planes or to recognize its own."""
    if not config.estimates:
        raise ValueError(f"identity={config.identity} holds no estimate of the design")
    tasks = evaluation_tasks(config, fleet.num_designs, rng)
    rewards, _, obs = evaluation_flights(state, fleet, tasks, config)
    true = task.design_parameters(fleet.vertices[tasks.design], config.ranges)  # (E, P)
    guess = obs[..., task.design_slice(config.ranges)]  # (T, E, P)
    return rewards.T, jnp.mean((guess - true) ** 2, axis=-1).T
