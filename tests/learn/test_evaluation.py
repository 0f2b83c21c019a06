"""``ppt.learn.evaluation``: the evaluation's tasks and its planned throws, built as a plain loop builds
them, deterministic across programs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.config import override
from ppt.learn import estimator, evaluation, observation, relabel, sac, task, vae
from ppt.learn.learner import make_train
from tests.learn.helpers import _config, _plain_parameters, reads_run, tiny, trained, trained_learner


def _reference_evaluation(state, fleet, config, rng):
    """Plain loop: each episode's previous trajectories kept in a Python list, encoded one by one."""
    tasks = evaluation.evaluation_tasks(config, fleet.num_designs, rng)
    E, n = tasks.design.shape[0], config.history
    previous = [[] for _ in range(E)]
    fly = jax.jit(lambda a, launch, target: relabel.fly(fleet, tasks.design, a, launch, target, config))
    rewards = []
    for t in range(n + 1):
        launch, target = tasks.launch[t], tasks.target[t]
        features = task.task_features(launch, target)
        z = np.zeros((E, n, config.vae.latent), np.float32)
        for e in range(E):
            for slot, (traj, mask) in enumerate(previous[e][::-1][:n]):
                z[e, n - 1 - slot] = np.asarray(vae.encode(state.vae, traj[None], mask[None], config.vae)[0][0])
        action = sac.act(state.sac, task.observation(features, jnp.asarray(z)), None, config.sac)
        flight = fly(action, launch, target)
        for e in range(E):
            previous[e].append((flight.trajectory[e], flight.mask[e]))
        rewards.append(np.asarray(task.reward(flight, features)))
    return np.stack(rewards, axis=1)


@reads_run("multistep")
def test_evaluation_history_is_built_as_a_plain_loop_builds_it():
    config, fleets, trainer = tiny("multistep")
    state, _ = trained("multistep")
    rng = jax.random.PRNGKey(5)
    got = np.asarray(jax.jit(trainer.evaluate)(state, fleets[1], rng))
    np.testing.assert_allclose(got, _reference_evaluation(state, fleets[1], config, rng), rtol=1e-4, atol=1e-4)
    assert got.shape == (config.evaluation.episodes, config.history + 1)


@reads_run("multistep")
def test_evaluation_is_deterministic_across_programs():
    config, fleets, trainer = tiny("multistep")
    state, _ = trained("multistep")
    r1 = np.asarray(jax.jit(trainer.evaluate)(state, fleets[1], jax.random.PRNGKey(0)))
    other = make_train(config, fleets[0])
    r2 = np.asarray(jax.jit(other.evaluate)(state, fleets[1], jax.random.PRNGKey(0)))
    np.testing.assert_array_equal(r1, r2)
    assert np.all(np.isfinite(r1)) and np.all(r1 <= 0)


def test_evaluation_tasks_cycle_the_designs_and_draw_fresh_targets_per_throw():
    config = _config("multistep", **{"evaluation.episodes": 6, "evaluation.designs": 3})
    tasks = evaluation.evaluation_tasks(config, 3, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(tasks.design, [0, 1, 2, 0, 1, 2])
    assert tasks.target.shape == (3, 6, 3) and tasks.launch.shape == (3, 6, 3)
    assert len({tuple(np.round(t, 6)) for t in np.asarray(tasks.target).reshape(-1, 3)}) == 18


def test_evaluation_tasks_of_a_large_training_pool_take_its_first_evaluation_designs():
    """A pool of more designs than episodes still evaluates evaluation.episodes."""
    config = _config("multistep", **{"evaluation.episodes": 6, "evaluation.designs": 3})
    tasks = evaluation.evaluation_tasks(config, 4096, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(tasks.design, [0, 1, 2, 0, 1, 2])
    smaller = evaluation.evaluation_tasks(config, 2, jax.random.PRNGKey(0))  # fewer designs: each more often
    np.testing.assert_array_equal(smaller.design, [0, 1, 0, 1, 0, 1])


@reads_run("onestep", "identity=estimate")
def test_evaluate_estimates_scores_each_evaluation_states_estimate_against_its_design(monkeypatch):
    config, fleets, _ = tiny("onestep", "identity=estimate")
    state, _ = trained("onestep", "identity=estimate")
    rng = jax.random.PRNGKey(2)
    rewards, errors = (np.asarray(x) for x in evaluation.evaluate_estimates(state, fleets[1], rng, config))
    assert errors.shape == (config.evaluation.episodes, config.history + 1) and np.all(errors > 0)
    np.testing.assert_array_equal(rewards, evaluation.evaluate(state, fleets[1], rng, config))  # the same flights
    tasks = evaluation.evaluation_tasks(config, fleets[1].num_designs, rng)
    true = _plain_parameters(fleets[1].vertices[np.asarray(tasks.design)], config)  # (E, P)
    monkeypatch.setattr(estimator, "estimate", lambda s, t, m, held: jnp.zeros((*held.shape[:-1], 16)))
    zero = np.asarray(evaluation.evaluate_estimates(state, fleets[1], rng, config)[1])  # estimate 0: the design's error
    np.testing.assert_allclose(zero, np.repeat((true**2).mean(-1, keepdims=True), config.history + 1, 1), rtol=1e-5)
    with pytest.raises(ValueError, match="no estimate"):
        evaluation.evaluate_estimates(state, fleets[1], rng, override(config, ["identity=privileged"]))


def _reference_planned_evaluation(state, fleet, config, rng):
    """Plain loop over the episode: throw t's state and its fitted, refined and corrected launch
    read throws 1..t-1 of the episode alone, kept in Python lists, newest in the history's last slot."""
    from ppt.learn import residual

    tasks = evaluation.evaluation_tasks(config, fleet.num_designs, rng)
    E, n = tasks.design.shape[0], config.history
    kept = [[] for _ in range(E)]  # (trajectory, mask, action) of each episode's throws so far
    fly = jax.jit(lambda a, launch, target: relabel.fly(fleet, tasks.design, a, launch, target, config))
    T, F = config.flight.record_points, 10
    rewards = []
    for t in range(n + 1):
        launch, target = tasks.launch[t], tasks.target[t]
        trajectory = np.zeros((E, n, T, F), np.float32)
        mask = np.zeros((E, n, T), bool)
        action_of = np.zeros((E, n, 3), np.float32)
        available = np.zeros((E, n), bool)
        for e in range(E):
            for slot, (traj, m, a) in enumerate(kept[e][::-1][:n]):
                trajectory[e, n - 1 - slot], mask[e, n - 1 - slot] = traj, m
                action_of[e, n - 1 - slot], available[e, n - 1 - slot] = a, True
        previous = residual.Previous(*(jnp.asarray(x) for x in (trajectory, mask, available, action_of)))
        features = task.task_features(launch, target, config.action_frame)
        obs = observation.observe(state.vae, state.estimator, features, *previous[:3], config)
        action = sac.act(state.sac, obs, None, config.sac)
        obs = residual.fitted_states(state.sac, obs, previous, launch, target, action, config)
        action = sac.act(state.sac, obs, None, config.sac)
        correct = residual.correction(state.sac, obs, previous, launch, target, config)
        action = sac.refine_to_zero_outcome(
            state.sac, obs, action, config.sac, config.planner.refine_steps, correction=correct
        )
        flight = fly(action, launch, target)
        for e in range(E):
            kept[e].append((np.asarray(flight.trajectory[e]), np.asarray(flight.mask[e]), np.asarray(action[e])))
        rewards.append(np.asarray(task.reward(flight, task.task_features(launch, target))))
    return np.stack(rewards, axis=1)


@pytest.mark.xdist_group("tiny_learner_multistep")
def test_the_default_learners_planned_throw_reads_only_the_episodes_earlier_throws():
    """Multistep evaluation of the default learner: throw k's fit, refinement and correction read
    throws 1..k-1 of its episode (a planning step that saw throw k's own outcome, or a throw of
    another episode, is caught), through the same replay as training."""
    config, fleets, trainer, _, state, _ = trained_learner("multistep")
    rng = jax.random.PRNGKey(5)
    got = np.asarray(jax.jit(trainer.evaluate)(state, fleets[1], rng))
    want = _reference_planned_evaluation(state, fleets[1], config, rng)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert np.all(np.isfinite(got)) and got.shape == (config.evaluation.episodes, config.history + 1)
