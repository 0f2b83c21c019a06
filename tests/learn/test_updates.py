"""``ppt.learn.updates``: the environment step, the plane store, the SAC batches and their weights,
the latent table, and the SAC and VAE updates, on replays built by hand and on the tiny runs."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ppt.config import override, preset
from ppt.learn import estimator, learner, observation, relabel, sac, task, updates, vae
from ppt.learn import replay as rb
from ppt.learn.updates import push_store, vae_updates
from tests.learn.helpers import (
    EPISODE_HISTORIES,
    K_ABOVE_ENVS,
    LATENT,
    _config,
    _encode_ids,
    _replay,
    _trajectory,
    _vae,
    reads_run,
    tiny,
    trained,
)


def test_fresh_weight_needs_every_referenced_throw():
    history = jnp.array([[-1, -1], [-1, 7], [3, 7], [3, 7]])
    available = jnp.array([[False, False], [False, True], [True, True], [False, True]])
    np.testing.assert_array_equal(updates.fresh_weight(history, available), [1, 1, 1, 0])


def _table(v, r, config, use):
    return updates.latent_table(v, r, config) if use else None


@pytest.mark.parametrize("use_table", [False, True], ids=["encoded", "table"])
@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_sac_batch_states_see_the_referenced_throws(setting, use_table):
    config = _config(setting)
    r, v = _replay(16, EPISODE_HISTORIES), _vae(config)
    ids = jnp.array([0, 1, 2, 4, 5], jnp.int32)
    batch = jax.jit(lambda r, ids: updates.sac_batch(v, r, ids, config, _table(v, r, config, use_table)))(r, ids)
    for row, i in enumerate(np.asarray(ids)):
        history = EPISODE_HISTORIES[i]
        # a multistep next state: the history shifted by one, this throw last; one-step: terminal.
        next_history = [*history[1:], int(i)] if setting == "multistep" else history
        obs_latents = np.asarray(batch.obs[row, task.TASK_FEATURES :]).reshape(2, LATENT)
        next_latents = np.asarray(batch.next_obs[row, task.TASK_FEATURES :]).reshape(2, LATENT)
        np.testing.assert_allclose(obs_latents, _encode_ids(v, r, history, config), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(next_latents, _encode_ids(v, r, next_history, config), rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(batch.obs[row, : task.TASK_FEATURES], np.arange(6) + 6 * i)
        next_task = -np.arange(6) - 6 * i if setting == "multistep" else np.arange(6) + 6 * i
        np.testing.assert_array_equal(batch.next_obs[row, : task.TASK_FEATURES], next_task)
    np.testing.assert_array_equal(batch.reward, -np.asarray(ids, np.float32))
    assert np.abs(np.asarray(batch.obs[:, task.TASK_FEATURES :])).sum() > 0  # latents are not all zero


@pytest.mark.parametrize("use_table", [False, True], ids=["encoded", "table"])
def test_transitions_whose_history_was_overwritten_get_weight_zero(use_table):
    # Capacity 4, six throws: ids 0 and 1 are overwritten by 4 and 5.
    histories = [[-1, -1], [-1, 0], [0, 1], [-1, 2], [2, 3], [3, 4]]
    config = _config("multistep")
    r, v = _replay(4, histories), _vae(config)
    ids = jnp.array([2, 3, 4, 5], jnp.int32)
    batch = updates.sac_batch(v, r, ids, config, _table(v, r, config, use_table))
    np.testing.assert_array_equal(batch.obs[0, task.TASK_FEATURES :], 0.0)  # throws 0 and 1 are gone: zeros
    held = set(range(2, 6))
    expected = [float(all(h == -1 or h in held for h in histories[i])) for i in (2, 3, 4, 5)]
    np.testing.assert_array_equal(batch.weight, expected)
    assert expected == [0.0, 1.0, 1.0, 1.0]


def test_estimated_states_whose_history_was_overwritten_get_weight_zero():
    histories = [[-1, -1], [-1, 0], [0, 1], [-1, 2], [2, 3], [3, 4]]  # as above: 0 and 1 overwritten
    config = _config("multistep", identity="estimate")
    r = _replay(4, histories)
    trajs, masks = zip(*(_trajectory(i) for i in range(16)))
    reader = estimator.init(jax.random.PRNGKey(0), jnp.asarray(np.stack(trajs)), jnp.asarray(np.stack(masks)), 16)
    batch = updates.sac_batch(None, r, jnp.array([2, 3, 4, 5], jnp.int32), config, estimator_state=reader)
    np.testing.assert_array_equal(batch.weight, [0.0, 1.0, 1.0, 1.0])
    assert observation.reads_history(config) and not observation.reads_history(
        _config("multistep", identity="privileged")
    )


@pytest.mark.parametrize("filled", [1, 5, 7, 9, 13])  # one throw, partly, one past a chunk, full, wrapped
def test_latent_table_encodes_every_held_slot_once_and_nothing_beyond(filled, monkeypatch):
    monkeypatch.setattr(updates, "LATENT_CHUNK", 3)  # several chunks, the last overlapping
    config = _config("multistep")
    r, v = _replay(9, [[-1, -1]] * filled), _vae(config)
    table = np.asarray(jax.jit(lambda r: updates.latent_table(v, r, config))(r))
    held = [int(i) for i in np.asarray(r.slot_id)]  # the id in each slot (-1: empty)
    np.testing.assert_allclose(table, _encode_ids(v, r, held, config), rtol=1e-4, atol=1e-5)
    assert (np.abs(table).sum(axis=1) > 0).sum() == min(filled, 9)


def test_the_latent_table_is_used_where_it_encodes_less():
    assert updates.uses_latent_table(preset("cpu", "multistep"))  # 18,432 slots against 16 x 256 x 6
    assert updates.uses_latent_table(preset("fast", "onestep"))
    assert not updates.uses_latent_table(preset("paper", "multistep"))  # one gradient step per throw
    assert not updates.uses_latent_table(override(preset("cpu", "multistep"), ["history=0"]))


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_transition_histories(setting):
    history = jnp.array([[-1, -1, 4], [1, 2, 3]])
    obs, nxt = updates.transition_histories(history, jnp.array([5, 9]), setting)
    np.testing.assert_array_equal(obs, history)
    np.testing.assert_array_equal(nxt, [[-1, 4, 5], [2, 3, 9]] if setting == "multistep" else history)


def _reference_vae_runs(envs, every, steps):
    """Plain reference: consecutive blocks of ``every`` throws, each learned from once, in the
    step that completes it."""
    due = {}
    for s in range(steps):
        count = envs * (s + 1)
        due[s] = [list(range(end - every, end)) for end in range(every, count + 1, every) if end > count - envs]
    return due


@pytest.mark.parametrize("envs, every", [(8, 2), (8, 8), (4, 8), (1, 6)])
def test_vae_learns_from_every_block_of_k_throws_once(envs, every):
    expected = _reference_vae_runs(envs, every, 12)
    for s in range(12):
        is_due, ids = updates.vae_update_ids(jnp.asarray(envs * (s + 1)), envs, every)
        got = np.asarray(ids).tolist() if bool(is_due) else []
        assert got == expected[s], (s, got, expected[s])


def _state_for_vae(config, count):
    histories = np.full((count, config.history), -1)
    r = _replay(12, histories)  # one capacity for every count, so each case's programs are the same
    return updates.TrainState(
        sac=None, vae=_vae(config), replay=r, plane_store=None, envs=None, rng=None,
        step=jnp.zeros((), jnp.int32), vae_updates=jnp.zeros((), jnp.int32),
    )  # fmt: skip


@pytest.mark.parametrize(
    "envs, every, count, due",
    [(4, 8, 8, True), (4, 8, 12, False), pytest.param(4, 2, 8, True, marks=pytest.mark.smoke)],  # smoke: CI time
)
def test_vae_update_applies_adam_steps_on_the_due_throws(envs, every, count, due):
    config = _config("multistep", envs=envs, vae_update_every=every)
    state = _state_for_vae(config, count)
    rng = jax.random.PRNGKey(3)
    new, updates, metrics = jax.jit(functools.partial(vae_updates, config=config))(state, rng)
    runs = max(1, envs // every)
    assert int(updates) == (runs if due else 0) and np.isfinite(float(metrics["vae_loss"])) == due
    # The loss of each run is the loss of the expected throws under the expected key: it pins
    # both. (Parameters are not compared one by one: Adam's first step is about +-lr for every
    # parameter, so rounding flips the sign of near-zero gradients.)
    expected, losses = state.vae, []
    update = jax.jit(vae.update, static_argnums=4)  # one program, not op by op
    for j in range(runs if due else 0):
        ids = np.arange(count - (runs - j) * every, count - (runs - j - 1) * every)
        traj, mask, _ = rb.lookup(state.replay, jnp.asarray(ids))
        expected, m = update(expected, traj, mask, jax.random.fold_in(rng, j), config.vae)
        losses.append(float(m["loss"]))
    if due:
        np.testing.assert_allclose(float(metrics["vae_loss"]), np.mean(losses), rtol=1e-3)
    changed = any(
        not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(state.vae.params))
    )
    assert changed == due


def test_episode_end_resets_design_and_history():
    envs = updates.Envs(
        design=jnp.array([1, 2]), history=jnp.array([[-1, 3], [4, 5]]),
        launch=jnp.zeros((2, 3)), target=jnp.zeros((2, 3)),
    )  # fmt: skip
    fresh = updates.Envs(
        design=jnp.array([7, 8]), history=jnp.full((2, 2), -1), launch=jnp.ones((2, 3)), target=2 * jnp.ones((2, 3))
    )
    ids = jnp.array([10, 11])
    going = updates.advance_envs(envs, ids, jnp.asarray(False), fresh)
    np.testing.assert_array_equal(going.design, [1, 2])
    np.testing.assert_array_equal(going.history, [[3, 10], [5, 11]])
    np.testing.assert_array_equal(going.target, fresh.target)
    ended = updates.advance_envs(envs, ids, jnp.asarray(True), fresh)
    np.testing.assert_array_equal(ended.design, [7, 8])
    np.testing.assert_array_equal(ended.history, -np.ones((2, 2)))


def _reference_push(store, design, ids):
    store = [list(row) for row in np.asarray(store)]
    for d, i in zip(np.asarray(design), np.asarray(ids)):
        store[d] = [*store[d][1:], int(i)]
    return np.array(store)


@pytest.mark.parametrize("n", [1, 3])  # n = 1: the history ablation's shortest history
def test_plane_store_keeps_each_designs_last_throws_in_order(n):
    rng = np.random.default_rng(0)
    store = jnp.full((4, n), rb.MISSING, jnp.int32)
    count = 0
    for batch in (1, 5, 2, 9, 3):
        design = jnp.asarray(rng.integers(0, 4, batch), jnp.int32)
        ids = jnp.arange(count, count + batch, dtype=jnp.int32)
        expected = _reference_push(store, design, ids)
        store = push_store(store, design, ids)
        np.testing.assert_array_equal(store, expected)
        count += batch


def test_store_positions_put_each_designs_newest_throws_last_and_drop_the_rest():
    """Design 0 throws four times in the batch, into a store of 2: its last two throws take slots 0
    and 1, the two before are out of range (2), never a slot a kept throw takes (a negative slot
    would: a device that applies the scatter out of order would then store a dropped throw)."""
    design = jnp.asarray([0, 1, 0, 0, 2, 0], jnp.int32)
    onehot = (design[:, None] == jnp.arange(3)[None]).astype(jnp.int32)
    np.testing.assert_array_equal(updates.store_positions(onehot, design, 2), [2, 1, 2, 0, 1, 1])
    np.testing.assert_array_equal(updates.store_positions(onehot, design, 4), [0, 3, 1, 2, 3, 3])


@reads_run("onestep", "history=0")
def test_a_miss_critic_regresses_each_throws_miss_vector():
    """``critic=miss``: the critics predict three numbers, the batch's outcomes are the misses its
    rewards are minus the length of (a stored throw's per-step miss, a relabelled one's path
    distance: centimetres apart), and the SAC steps learn from them. On the replay of the n = 0
    run (its programs compiled already); a whole run trains under make smoke (tuning's test)."""
    config, fleets, trainer = tiny("onestep", "history=0")
    state, _ = trained("onestep", "history=0")
    miss = override(config, ["critic=miss", "relabel=0.5"])
    agent = sac.init(jax.random.PRNGKey(3), observation.obs_dim(miss), relabel.ACTION_DIM, miss.sac, learner.MISS_DIM)
    after, metrics = jax.jit(functools.partial(updates.sac_updates, config=miss))(
        state.replace(sac=agent), jax.random.PRNGKey(1)
    )
    assert jax.tree.leaves(after.sac.critic)[-1].shape[-1] == learner.MISS_DIM
    assert all(np.isfinite(float(v)) for v in metrics.values()) and float(metrics["q"]) < 0  # Q is minus a length
    assert not np.array_equal(jax.tree.leaves(after.sac.actor)[0], jax.tree.leaves(agent.actor)[0])
    ids = rb.sample(state.replay, jax.random.PRNGKey(0), 256)
    batch = updates.sac_batch(state.vae, state.replay, ids, miss, rng=jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.linalg.norm(batch.outcome, axis=-1), -np.asarray(batch.reward), atol=0.05)
    assert np.abs(np.asarray(batch.outcome)).min(axis=0).max() < 1.0 and np.all(np.asarray(batch.outcome).std(0) > 0.1)
    value = updates.critic_value(miss)  # Q: minus the predicted miss's length
    np.testing.assert_allclose(value(batch.outcome), -np.linalg.norm(batch.outcome, axis=-1), rtol=1e-5, atol=1e-6)
    rewards = np.asarray(jax.jit(trainer.evaluate)(after, fleets[1], jax.random.PRNGKey(0)))  # the actor alone acts
    assert np.all(np.isfinite(rewards))


@pytest.mark.parametrize("identity", ["vae", "summary", "privileged", "none"])
@pytest.mark.parametrize("history", [0, 1, 5])
def test_the_vae_trains_exactly_when_the_states_read_its_latents(identity, history):
    config = _config("onestep", history=history, identity=identity)
    assert updates.trains_vae(config) == (identity == "vae" and history >= 1)


@reads_run("onestep")
@pytest.mark.parametrize("steps", [1, 2])  # 2: the tiny preset's, whose program the relabelling test compiles too
def test_sac_updates_take_g_steps_once_learning_starts(steps):
    """Every G >= 1 (the paper preset's G = 1 included) updates the agent once ``learning_starts``
    throws are held, and leaves it untouched before."""
    config, _, _ = tiny("onestep")
    state, _ = trained("onestep")
    config = override(config, [f"gradient_steps={steps}"])
    update = jax.jit(functools.partial(updates.sac_updates, config=config))
    after, metrics = update(state, jax.random.PRNGKey(1))
    agent = after.sac
    adam_steps = lambda a: int(optax.tree_utils.tree_get(a.critic_opt, "count"))  # noqa: E731
    assert adam_steps(agent) == adam_steps(state.sac) + steps
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert not np.array_equal(jax.tree.leaves(agent.actor)[0], jax.tree.leaves(state.sac.actor)[0])
    held = jnp.asarray(config.learning_starts - 1, state.replay.count.dtype)
    early = state.replace(replay=state.replay.replace(count=held))
    after, metrics = update(early, jax.random.PRNGKey(1))
    for a, b in zip(jax.tree.leaves(after.sac), jax.tree.leaves(state.sac)):
        np.testing.assert_array_equal(a, b)
    assert all(np.isnan(float(v)) for v in metrics.values())


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_zero_gradient_steps_leave_the_agent_untouched():
    config, _, trainer = tiny("multistep", *K_ABOVE_ENVS)
    state, metrics = trained("multistep", *K_ABOVE_ENVS)
    start = jax.jit(trainer.init)(jax.random.PRNGKey(0), trainer.data)
    for a, b in zip(jax.tree.leaves(state.sac), jax.tree.leaves(start.sac)):
        np.testing.assert_array_equal(a, b)
    assert np.all(np.isnan(metrics["critic_loss"])) and int(state.replay.count) == config.throws


def test_new_episodes_draw_their_planes_from_the_whole_store():
    config = _config("multistep", designs=10, envs=4)
    drawn = np.concatenate([np.asarray(updates.new_envs(jax.random.PRNGKey(e), config).design) for e in range(25)])
    assert drawn.shape == (100,) and set(drawn.tolist()) == set(range(10))


def test_the_latent_table_and_the_encoded_states_see_only_the_vaes_parts():
    config = _config("multistep", **{"vae.parts": "position"})
    r, v = _replay(16, EPISODE_HISTORIES), _vae(config)
    moved = r.replace(trajectory=r.trajectory.at[..., 3:].set(7.0))  # velocities and orientations
    shifted = r.replace(trajectory=r.trajectory.at[..., :3].add(1.0))  # positions
    ids = jnp.array([1, 2, 4, 5], jnp.int32)
    table = jax.jit(lambda r: updates.latent_table(v, r, config))
    obs = jax.jit(lambda r: updates.sac_batch(v, r, ids, config).obs)
    np.testing.assert_array_equal(table(moved), table(r))
    np.testing.assert_array_equal(obs(moved), obs(r))
    assert np.abs(np.asarray(obs(r)[:, task.TASK_FEATURES :])).sum() > 0
    assert not np.allclose(table(shifted), table(r)) and not np.allclose(obs(shifted), obs(r))
