"""``ppt.learn.observation``: what the agent's state holds of the plane under each identity (latents,
summaries, the design's parameters, the estimate), against plain references, in training and evaluation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.learn import estimator, evaluation, observation, relabel, sac, task, updates, vae
from ppt.learn import replay as rb
from ppt.learn.bank import bank_transitions
from ppt.learn.learner import make_train
from ppt.sim.model import PhysicsConfig
from ppt.sim.throw import Flight
from tests.learn.helpers import (
    EPISODE_HISTORIES,
    _config,
    _encode_ids,
    _plain_parameters,
    _replay,
    _trajectory,
    _vae,
    reads_run,
    tiny,
    trained,
    trained_learner,
)


def test_missing_and_overwritten_throws_have_zero_latents():
    config = _config("multistep")
    r, v = _replay(4, [[-1, -1]] * 6), _vae(config)  # capacity 4: ids 0, 1 overwritten
    z = np.asarray(observation.throw_features(v, *rb.lookup(r, jnp.array([[-1, 0], [1, 5], [3, 4]])), config))
    assert np.all(z[0] == 0) and np.all(z[1, 0] == 0)
    assert np.all(np.abs(z[1, 1]) > 0) and np.all(np.abs(z[2]) > 0)
    np.testing.assert_allclose(z[2], _encode_ids(v, r, [3, 4], config), rtol=1e-4, atol=1e-5)


def _plain_summary(ids, r, config):
    """NumPy reference: per id its first point's velocity, the x, y of its last valid point and
    valid points x the record interval."""
    dt = PhysicsConfig().timestep
    interval = config.flight.record_every(dt) * dt
    out = np.zeros((len(ids), task.SUMMARY_FEATURES), np.float32)
    for j, i in enumerate(ids):
        if i >= 0 and int(r.slot_id[i % r.capacity]) == i:
            traj, mask = _trajectory(i)
            last = np.flatnonzero(mask)[-1]
            out[j] = (*traj[0, 3:6], traj[last, 0], traj[last, 1], mask.sum() * interval)
    return out


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_summary_states_are_plain_summaries_of_the_referenced_throws(setting):
    config = _config(setting, identity="summary")
    r, v = _replay(4, EPISODE_HISTORIES), _vae(config)  # capacity 4: throws 0 and 1 overwritten
    ids = jnp.array([2, 3, 4, 5], jnp.int32)
    assert not updates.uses_latent_table(config)
    batch = jax.jit(lambda r, ids: updates.sac_batch(v, r, ids, config))(r, ids)
    assert batch.obs.shape == (4, observation.obs_dim(config)) == (4, task.TASK_FEATURES + 2 * task.SUMMARY_FEATURES)
    for row, i in enumerate(np.asarray(ids)):
        history = EPISODE_HISTORIES[i]
        next_history = [*history[1:], int(i)] if setting == "multistep" else history
        got = np.asarray(batch.obs[row, task.TASK_FEATURES :]).reshape(2, -1)
        np.testing.assert_allclose(got, _plain_summary(history, r, config), rtol=1e-6)
        got_next = np.asarray(batch.next_obs[row, task.TASK_FEATURES :]).reshape(2, -1)
        np.testing.assert_allclose(got_next, _plain_summary(next_history, r, config), rtol=1e-6)
    np.testing.assert_array_equal(batch.weight, [0.0, 1.0, 1.0, 1.0])  # throw 2 refers to the lost 0 and 1
    acting = np.asarray(observation.throw_features(v, *rb.lookup(r, jnp.array([[-1, 0], [4, 5]])), config))
    np.testing.assert_allclose(
        acting.reshape(-1, task.SUMMARY_FEATURES), _plain_summary([-1, 0, 4, 5], r, config), rtol=1e-6
    )
    assert np.all(acting[1] != 0)


def _stub_flight(design, config):
    """A flight of every plane that stays at its launch (the state's construction needs no physics)."""
    B, T = design.shape[0], config.flight.record_points
    zero = jnp.zeros(B)
    return Flight(
        trajectory=jnp.zeros((B, T, 10)), mask=jnp.ones((B, T), bool), min_distance=zero + 1.0,
        landing_position=jnp.zeros((B, 3)), landing_time=zero, landed=zero > 0, diverged=zero > 0,
    )  # fmt: skip


def test_privileged_states_carry_the_design_parameters_in_training_and_evaluation(monkeypatch):
    config, fleets, trainer = tiny("multistep", "identity=privileged")
    seen = []

    def act(agent, obs, rng, sac_config):  # what the agent is shown, in training and in evaluation
        jax.debug.callback(lambda o: seen.append(np.asarray(o)), obs)
        return jnp.zeros((obs.shape[0], relabel.ACTION_DIM))

    monkeypatch.setattr(relabel, "fly", lambda fleet, design, *_, **__: _stub_flight(design, config))
    monkeypatch.setattr(sac, "act", act)
    P = int(np.sum(np.asarray(config.ranges.bounds()[1]) > np.asarray(config.ranges.bounds()[0])))
    assert observation.obs_dim(config) == task.TASK_FEATURES + P and P == 16  # B, B', C, C' (x, y, z); M, M' (x, y)

    trainer = make_train(config, fleets[0])
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0), trainer.data)
    state = state.replace(replay=state.replay.replace(count=jnp.asarray(config.learning_starts)))  # the policy acts
    after, _ = jax.jit(lambda s, k: updates.env_step(s, fleets[0], k, config))(state, jax.random.PRNGKey(1))
    expected = _plain_parameters(fleets[0].vertices[np.asarray(state.envs.design)], config)
    (obs,) = seen
    np.testing.assert_allclose(obs[:, task.TASK_FEATURES :], expected, rtol=1e-5, atol=1e-6)
    stored = np.asarray(after.replay.task)[config.learning_starts % config.replay_capacity :][: config.envs]
    np.testing.assert_array_equal(stored, obs)  # SAC learns from the states the agent acted on
    ids = jnp.arange(config.envs, dtype=jnp.int32) + config.learning_starts
    batch = jax.jit(lambda s: updates.sac_batch(s.vae, s.replay, ids, config))(after)
    np.testing.assert_array_equal(batch.obs, obs)

    seen.clear()
    tasks = evaluation.evaluation_tasks(config, fleets[1].num_designs, jax.random.PRNGKey(2))
    jax.jit(lambda s: evaluation.evaluation_flights(s, fleets[1], tasks, config))(state)
    expected = _plain_parameters(fleets[1].vertices[np.asarray(tasks.design)], config)
    assert len(seen) == config.history + 1 and len(set(np.asarray(tasks.design).tolist())) > 1
    for obs in seen:
        np.testing.assert_allclose(obs[:, task.TASK_FEATURES :], expected, rtol=1e-5, atol=1e-6)
    assert np.abs(expected[0] - expected[1]).max() > 0.1 and np.abs(expected).max() <= 1.5


@pytest.mark.parametrize(
    "setting",
    [pytest.param("onestep", marks=reads_run("onestep", "identity=estimate")),
     pytest.param("multistep", marks=pytest.mark.smoke)],  # smoke: CI time
)  # fmt: skip
def test_estimated_states_hold_the_estimate_from_the_history_in_training_and_evaluation(setting, monkeypatch):
    """The agent sees the task, the estimator's reading of the throws it refers to and the share of
    them held: when it acts, when it evaluates and when SAC learns; the replay keeps the task
    features alone (the estimator learns from its bank), so the true design cannot reach the agent."""
    config, fleets, trainer = tiny(setting, "identity=estimate")
    state, _ = trained(setting, "identity=estimate")
    P = task.design_slice(config.ranges).stop - task.TASK_FEATURES
    assert P == 16 and observation.obs_dim(config) == task.TASK_FEATURES + P + 1
    assert observation.task_dim(config) == task.TASK_FEATURES == state.replay.task.shape[-1]

    def expected(reader, replay, features, history):
        trajectory, mask, held = rb.lookup(replay, history)
        guess = estimator.estimate(reader, trajectory, mask, held)
        share = np.asarray(held).mean(-1, keepdims=True)
        return np.concatenate([np.asarray(features), np.asarray(guess), share], -1)

    seen = []

    def act(agent, obs, rng, sac_config):
        jax.debug.callback(lambda o: seen.append(np.asarray(o)), obs)
        return jnp.zeros((obs.shape[0], relabel.ACTION_DIM))

    monkeypatch.setattr(sac, "act", act)
    step = jax.jit(lambda s, k: updates.env_step(s, fleets[0], k, config)[0])
    state = step(step(state, jax.random.PRNGKey(10)), jax.random.PRNGKey(11))  # multistep: two throws into episodes
    after = step(state, jax.random.PRNGKey(1))
    history = updates.acting_history(state, config)
    features = observation.state_task(fleets[0], state.envs.design, state.envs.launch, state.envs.target, config)
    obs = seen[-1]
    np.testing.assert_allclose(obs, expected(state.estimator, state.replay, features, history), rtol=1e-5, atol=1e-6)
    assert obs[:, -1].mean() > 0 and np.abs(obs[:, task.TASK_FEATURES : -1]).max() > 0
    true = _plain_parameters(fleets[0].vertices[np.asarray(state.envs.design)], config)
    assert not np.allclose(obs[:, task.TASK_FEATURES : -1], true, atol=0.05)  # an estimate, not the design

    ids = jnp.arange(config.envs, dtype=jnp.int32) + after.replay.count - config.envs
    batch = jax.jit(lambda s: updates.sac_batch(s.vae, s.replay, ids, config, estimator_state=s.estimator))(after)
    slots = np.asarray(ids) % config.replay_capacity
    stored = after.replay.history[slots]
    np.testing.assert_allclose(
        batch.obs, expected(after.estimator, after.replay, after.replay.task[slots], stored), rtol=1e-5, atol=1e-6
    )
    if setting == "multistep":
        following = rb.shift_in(stored, ids)
        np.testing.assert_allclose(
            batch.next_obs, expected(after.estimator, after.replay, after.replay.next_task[slots], following),
            rtol=1e-5, atol=1e-6,
        )  # fmt: skip

    seen.clear()
    tasks = evaluation.evaluation_tasks(config, fleets[1].num_designs, jax.random.PRNGKey(2))
    jax.jit(lambda s: evaluation.evaluation_flights(s, fleets[1], tasks, config))(state)
    assert len(seen) == config.history + 1
    np.testing.assert_allclose(
        [o[:, -1].mean() for o in seen], np.arange(config.history + 1) / config.history, rtol=1e-6
    )


@pytest.mark.parametrize(  # a group per setting: the multistep run is test_evaluation's too, trained once
    "setting", [pytest.param(s, marks=pytest.mark.xdist_group(f"tiny_learner_{s}")) for s in ("onestep", "multistep")]
)
def test_the_default_learners_state_holds_the_estimate_and_the_latents(setting):
    """``vae+estimate``: the task features, the estimator's reading of the history, the share held,
    then the VAE's latent of each previous throw; the VAE learns, the critics regress miss vectors
    on batches a quarter of which are the bank's."""
    config, fleets, trainer, bank, state, metrics = trained_learner(setting)
    n, L = config.history, config.vae.latent
    assert observation.obs_dim(config) == task.design_slice(config.ranges).stop + 1 + n * L
    assert state.vae_updates > 0 and np.isfinite(metrics["critic_loss"][-1])
    ids = jnp.arange(8, dtype=jnp.int32) + state.replay.count - 8
    batch = updates.sac_batch(state.vae, state.replay, ids, config, estimator_state=state.estimator)
    history = state.replay.history[ids % state.replay.capacity]
    trajectory, mask, available = rb.lookup(state.replay, history)
    guess = estimator.estimate(state.estimator, trajectory, mask, available)
    z = jnp.where(available[..., None], vae.encode(state.vae, trajectory, mask, config.vae)[0], 0.0)
    part = task.design_slice(config.ranges)
    np.testing.assert_allclose(batch.obs[:, part], guess, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batch.obs[:, part.stop], available.mean(-1), rtol=1e-6)
    np.testing.assert_allclose(batch.obs[:, part.stop + 1 :], z.reshape(8, n * L), rtol=1e-5, atol=1e-6)
    assert batch.outcome.shape == (8, 3)
    # a banked transition's latents are its plane's other throws, held in the history's last slots
    banked = bank_transitions(bank, state.estimator, jax.random.PRNGKey(1), 64, config, state.vae)
    held = np.asarray(banked.obs[:, part.stop]) * n
    latents = np.asarray(banked.obs[:, part.stop + 1 :]).reshape(64, n, L)
    for k, row in zip(np.round(held).astype(int), latents):
        assert np.all(row[: n - k] == 0) and np.all(np.any(row[n - k :] != 0, axis=-1))
    assert len(set(np.round(held).astype(int))) > 1
