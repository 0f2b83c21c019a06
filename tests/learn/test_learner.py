"""The learner's pieces against plain-Python references, and the assembled program on the tiny preset.

The unit tests build replays by hand (no simulator), so they say exactly which throws each state
refers to; the end-to-end tests fly tiny planes for a few steps.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ppt import checkpoint
from ppt.config import override, preset
from ppt.host import build_fleets
from ppt.learn import estimator, learner, sac, task, vae
from ppt.learn import replay as rb
from ppt.learn.learner import make_train, push_store
from ppt.sim.throw import ActionBounds, Flight, launch_from_action

POINTS, LATENT = 8, 4


@functools.cache
def tiny(setting: str, *overrides: str):
    config = override(preset("tiny", setting), list(overrides))
    fleets = build_fleets(config)
    return config, fleets, make_train(config, fleets[0])


def run(trainer, config, key=0):
    state = jax.jit(trainer.init)(jax.random.PRNGKey(key))
    chunk = jax.jit(trainer.chunk)
    metrics = []
    for _ in range(config.chunks):
        state, m = chunk(state)
        metrics.append(jax.tree.map(np.asarray, m))
    return state, {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}


@functools.cache
def trained(setting: str, *overrides: str):
    config, _, trainer = tiny(setting, *overrides)
    return run(trainer, config)


def reads_run(setting: str, *overrides: str):
    """The xdist group of the tests that read one memoized tiny run: make test's --dist loadgroup
    gives them one worker, which trains it and compiles its programs once; spread over both
    workers, each would."""
    return pytest.mark.xdist_group("tiny_" + "_".join((setting, *overrides)))


RUN_SETTINGS = [pytest.param(setting, marks=reads_run(setting)) for setting in ("onestep", "multistep")]


# --- hand-built replays --------------------------------------------------------------------------


def _config(setting, history=2, **extra):
    args = [f"history={history}", f"vae.latent={LATENT}", f"flight.record_points={POINTS}"]
    return override(preset("tiny", setting), args + [f"{k}={v}" for k, v in extra.items()])


def _trajectory(i):
    """A distinct, recognisable trajectory per throw id (T, 10), its mask valid up to a length."""
    t = np.linspace(0, 1, POINTS)
    traj = np.stack([np.sin(t * (i + 1) + k) for k in range(10)], axis=-1).astype(np.float32)
    mask = np.arange(POINTS) < 3 + i % (POINTS - 3)
    return traj, mask


def _replay(capacity, histories):
    """A replay holding throws 0, 1, ... whose stored histories are ``histories`` (N, n)."""
    histories = np.asarray(histories, np.int32)
    N, n = histories.shape
    r = rb.init(capacity, n, 3, POINTS, 10)
    trajs, masks = zip(*(_trajectory(i) for i in range(N)))
    return rb.add(
        r, jnp.arange(N * 6, dtype=jnp.float32).reshape(N, 6), -jnp.arange(N * 6, dtype=jnp.float32).reshape(N, 6),
        jnp.zeros((N, 3)), -jnp.arange(N, dtype=jnp.float32), jnp.zeros(N, bool), jnp.asarray(histories),
        jnp.asarray(np.stack(trajs)), jnp.asarray(np.stack(masks)),
    )[0]  # fmt: skip


def _vae(config):
    trajs, masks = zip(*(_trajectory(i) for i in range(16)))
    return vae.init(jax.random.PRNGKey(0), jnp.asarray(np.stack(trajs)), jnp.asarray(np.stack(masks)), config.vae)


def _encode_ids(v, r, ids, config):
    """Plain reference: encode each listed id on its own; zeros for MISSING or overwritten ids."""
    out = np.zeros((len(ids), LATENT), np.float32)
    for j, i in enumerate(ids):
        if i >= 0 and int(r.slot_id[i % r.capacity]) == i:
            traj, mask = _trajectory(i)
            out[j] = np.asarray(vae.encode(v, traj[None], mask[None], config.vae)[0][0])
    return out


EPISODE_HISTORIES = [[-1, -1], [-1, 0], [0, 1], [-1, -1], [-1, 3], [3, 4]]  # two multistep episodes of 3


def _table(v, r, config, use):
    return learner.latent_table(v, r, config) if use else None


@pytest.mark.parametrize("use_table", [False, True], ids=["encoded", "table"])
@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_sac_batch_states_see_the_referenced_throws(setting, use_table):
    config = _config(setting)
    r, v = _replay(16, EPISODE_HISTORIES), _vae(config)
    ids = jnp.array([0, 1, 2, 4, 5], jnp.int32)
    batch = jax.jit(lambda r, ids: learner.sac_batch(v, r, ids, config, _table(v, r, config, use_table)))(r, ids)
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


def _launch_and_target(features):
    """The launch (0, 0, h) and target that task features (N, 6) were computed from."""
    launch = np.stack([np.zeros(len(features)), np.zeros(len(features)), features[:, 0]], axis=-1)
    direction = features[:, 3:6]
    return launch, launch + direction * (features[:, 2] / np.linalg.norm(direction, axis=-1))[:, None]


def _relabel_replay(count=64, extra=2):
    """Straight flights from (0, 0, 3), stored with task features of targets of their own and
    ``extra`` numbers more per state (the privileged identity's design parameters)."""
    rng = np.random.default_rng(1)
    launch = np.stack([np.zeros(count), np.zeros(count), rng.uniform(1.0, 5.0, count)], axis=-1)
    ends = np.stack([rng.uniform(-4, 4, count), rng.uniform(3, 11, count), np.zeros(count)], axis=-1)
    t = np.linspace(0, 1, POINTS)[None, :, None]
    trajectory = np.zeros((count, POINTS, 10), np.float32)
    trajectory[..., :3] = launch[:, None] + t * (ends - launch)[:, None]
    trajectory[..., 3:6] = (ends - launch)[:, None]  # the straight flight's velocity, in a second
    target = np.asarray(task.sample_targets(jax.random.PRNGKey(5), count, task.TaskConfig()))
    features = np.concatenate([task.task_features(launch, target), rng.normal(size=(count, extra))], axis=-1)
    r = rb.init(count, 2, 3, POINTS, 10, 6 + extra)
    r = rb.add(
        r, jnp.asarray(features, jnp.float32), jnp.zeros((count, 6 + extra)), jnp.zeros((count, 3)),
        -jnp.arange(count, dtype=jnp.float32), jnp.zeros(count, bool), jnp.full((count, 2), -1, jnp.int32),
        jnp.asarray(trajectory), jnp.ones((count, POINTS), bool),
    )[0]  # fmt: skip
    return r, ends


def test_relabelled_transitions_score_their_flights_against_new_targets():
    r, ends = _relabel_replay()
    slots = jnp.arange(64)
    config = _config("onestep", relabel=1.0)
    features, _, reward, _ = map(np.asarray, learner.relabel(r, slots, jax.random.PRNGKey(0), config))
    stored = np.asarray(r.task)
    np.testing.assert_array_equal(features[:, 6:], stored[:, 6:])  # what else a state holds is kept
    np.testing.assert_array_equal(features[:, 0], stored[:, 0])  # the launch height is the throw's own
    launch, target = _launch_and_target(features)
    old_launch, old_target = _launch_and_target(stored)
    np.testing.assert_allclose(launch, old_launch)
    assert np.all(np.linalg.norm(target - old_target, axis=-1) > 1e-3)  # every target is new
    radius, angle = np.hypot(target[:, 0], target[:, 1]), np.degrees(np.arctan2(-target[:, 0], target[:, 1]))
    lo, hi = config.task.radius
    assert np.all((radius > lo - 1e-4) & (radius < hi + 1e-4)) and np.all(np.abs(angle) < 30.01)
    # the reward is the miss of the straight flight from the launch to its end, by plain geometry
    along = np.clip(np.sum((target - launch) * (ends - launch), -1) / np.sum((ends - launch) ** 2, -1), 0, 1)
    miss = np.linalg.norm(launch + along[:, None] * (ends - launch) - target, axis=-1)
    np.testing.assert_allclose(reward, -miss, rtol=1e-4, atol=1e-4)


def test_a_relabel_fraction_replaces_that_share_and_leaves_the_rest_as_stored():
    r, _ = _relabel_replay(count=512)
    slots = jnp.arange(512)
    stored_features, stored_reward = np.asarray(r.task), np.asarray(r.reward)
    for fraction in (0.0, 0.3):
        config = _config("onestep", relabel=fraction)
        features, _, reward, _ = map(np.asarray, learner.relabel(r, slots, jax.random.PRNGKey(2), config))
        kept = np.all(features == stored_features, axis=-1)
        np.testing.assert_array_equal(reward[kept], stored_reward[kept])
        assert np.all(reward[~kept] != stored_reward[~kept])
        assert abs((~kept).mean() - fraction) < 0.07


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_relabelling_changes_a_states_target_and_reward_and_nothing_else(setting):
    """The history's latents, the action, the weights and (multistep) the next state are the stored
    ones: a throw's flight, and so everything after it, does not depend on its target. (A one-step
    transition is terminal: its next state is its state, never bootstrapped.)"""
    config = _config(setting, relabel=1.0)
    r, v = _replay(16, EPISODE_HISTORIES), _vae(config)
    ids = jnp.array([0, 1, 2, 4, 5], jnp.int32)
    stored = learner.sac_batch(v, r, ids, config)
    relabelled = learner.sac_batch(v, r, ids, config, rng=jax.random.PRNGKey(3))
    np.testing.assert_array_equal(relabelled.obs[:, task.TASK_FEATURES :], stored.obs[:, task.TASK_FEATURES :])
    for name in ("action", "done", "weight", *(("next_obs",) if setting == "multistep" else ())):
        np.testing.assert_array_equal(getattr(relabelled, name), getattr(stored, name))
    assert np.all(np.asarray(relabelled.obs[:, 1:6] != stored.obs[:, 1:6]).any(axis=-1))
    np.testing.assert_array_equal(relabelled.obs[:, 0], stored.obs[:, 0])
    assert np.all(np.asarray(relabelled.reward != stored.reward))


@reads_run("onestep")
def test_relabelling_reaches_the_sac_updates():
    config, _, _ = tiny("onestep")
    state, _ = trained("onestep")
    agents = {}
    for fraction in (0.0, 1.0):
        c = override(config, [f"relabel={fraction}"])
        after, _ = jax.jit(functools.partial(learner.sac_updates, config=c))(state, jax.random.PRNGKey(1))
        agents[fraction] = after.sac
    critic = lambda a: jax.tree.leaves(a.critic)[0]  # noqa: E731
    assert not np.array_equal(critic(agents[0.0]), critic(agents[1.0]))


@reads_run("onestep")
def test_the_recorded_path_of_each_stored_throw_gives_back_its_reward():
    """What relabelling scores a throw by, the path through its recorded points, misses each
    training throw's own target by what the simulator measured at every physics step, to within a
    centimetre or two."""
    config, _, _ = tiny("onestep")
    state, _ = trained("onestep")
    r = state.replay
    held = min(int(r.count), r.capacity)
    _, target = _launch_and_target(np.asarray(r.task[:held, :6]))
    miss = task.path_distance(r.trajectory[:held, :, :3], r.mask[:held], jnp.asarray(target, jnp.float32))
    np.testing.assert_allclose(np.asarray(miss), -np.asarray(r.reward[:held]), rtol=0, atol=0.025)


@pytest.mark.parametrize("use_table", [False, True], ids=["encoded", "table"])
def test_transitions_whose_history_was_overwritten_get_weight_zero(use_table):
    # Capacity 4, six throws: ids 0 and 1 are overwritten by 4 and 5.
    histories = [[-1, -1], [-1, 0], [0, 1], [-1, 2], [2, 3], [3, 4]]
    config = _config("multistep")
    r, v = _replay(4, histories), _vae(config)
    ids = jnp.array([2, 3, 4, 5], jnp.int32)
    batch = learner.sac_batch(v, r, ids, config, _table(v, r, config, use_table))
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
    reader = estimator.init(jax.random.PRNGKey(0), jnp.asarray(np.stack(trajs)), jnp.asarray(np.stack(masks)), 16,
                            config.estimator)  # fmt: skip
    batch = learner.sac_batch(None, r, jnp.array([2, 3, 4, 5], jnp.int32), config, estimator_state=reader)
    np.testing.assert_array_equal(batch.weight, [0.0, 1.0, 1.0, 1.0])
    assert learner.reads_history(config) and not learner.reads_history(_config("multistep", identity="privileged"))


@pytest.mark.parametrize("filled", [1, 5, 7, 9, 13])  # one throw, partly, one past a chunk, full, wrapped
def test_latent_table_encodes_every_held_slot_once_and_nothing_beyond(filled, monkeypatch):
    monkeypatch.setattr(learner, "LATENT_CHUNK", 3)  # several chunks, the last overlapping
    config = _config("multistep")
    r, v = _replay(9, [[-1, -1]] * filled), _vae(config)
    table = np.asarray(jax.jit(lambda r: learner.latent_table(v, r, config))(r))
    held = [int(i) for i in np.asarray(r.slot_id)]  # the id in each slot (-1: empty)
    np.testing.assert_allclose(table, _encode_ids(v, r, held, config), rtol=1e-4, atol=1e-5)
    assert (np.abs(table).sum(axis=1) > 0).sum() == min(filled, 9)


def test_the_latent_table_is_used_where_it_encodes_less():
    assert learner.uses_latent_table(preset("cpu", "multistep"))  # 18,432 slots against 16 x 256 x 6
    assert learner.uses_latent_table(preset("fast", "onestep"))
    assert not learner.uses_latent_table(preset("paper", "multistep"))  # one gradient step per throw
    assert not learner.uses_latent_table(override(preset("cpu", "multistep"), ["history=0"]))


def test_fresh_weight_needs_every_referenced_throw():
    history = jnp.array([[-1, -1], [-1, 7], [3, 7], [3, 7]])
    available = jnp.array([[False, False], [False, True], [True, True], [False, True]])
    np.testing.assert_array_equal(learner.fresh_weight(history, available), [1, 1, 1, 0])


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_transition_histories(setting):
    history = jnp.array([[-1, -1, 4], [1, 2, 3]])
    obs, nxt = learner.transition_histories(history, jnp.array([5, 9]), setting)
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
        is_due, ids = learner.vae_update_ids(jnp.asarray(envs * (s + 1)), envs, every)
        got = np.asarray(ids).tolist() if bool(is_due) else []
        assert got == expected[s], (s, got, expected[s])


def _state_for_vae(config, count):
    histories = np.full((count, config.history), -1)
    r = _replay(12, histories)  # one capacity for every count, so each case's programs are the same
    return learner.TrainState(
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
    new, updates, metrics = jax.jit(functools.partial(learner.vae_updates, config=config))(state, rng)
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
    envs = learner.Envs(
        design=jnp.array([1, 2]), history=jnp.array([[-1, 3], [4, 5]]),
        launch=jnp.zeros((2, 3)), target=jnp.zeros((2, 3)),
    )  # fmt: skip
    fresh = learner.Envs(
        design=jnp.array([7, 8]), history=jnp.full((2, 2), -1), launch=jnp.ones((2, 3)), target=2 * jnp.ones((2, 3))
    )
    ids = jnp.array([10, 11])
    going = learner.advance_envs(envs, ids, jnp.asarray(False), fresh)
    np.testing.assert_array_equal(going.design, [1, 2])
    np.testing.assert_array_equal(going.history, [[3, 10], [5, 11]])
    np.testing.assert_array_equal(going.target, fresh.target)
    ended = learner.advance_envs(envs, ids, jnp.asarray(True), fresh)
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
    np.testing.assert_array_equal(learner.store_positions(onehot, design, 2), [2, 1, 2, 0, 1, 1])
    np.testing.assert_array_equal(learner.store_positions(onehot, design, 4), [0, 3, 1, 2, 3, 3])


# --- the assembled program -----------------------------------------------------------------------


@pytest.mark.parametrize("setting", RUN_SETTINGS)
def test_fused_step_runs_and_fills_replay(setting):
    config, _, _ = tiny(setting)
    state, metrics = trained(setting)
    assert int(state.step) == config.steps and int(state.replay.count) == config.throws
    assert np.all(np.isfinite(metrics["reward"])) and np.all(metrics["reward"] <= 0)
    learning = np.arange(1, config.steps + 1) * config.envs >= config.learning_starts
    assert np.all(np.isfinite(metrics["critic_loss"][learning])) and np.all(np.isnan(metrics["critic_loss"][~learning]))
    assert int(state.vae_updates) == config.throws // config.vae_update_every


@reads_run("onestep")
def test_train_is_init_then_every_chunk_in_one_program():
    """``make_train``'s pure ``train(rng)`` (PureJaxRL's shape): one scan over the chunks gives the
    state and the metrics, one row per step, of running them one by one."""
    config, _, trainer = tiny("onestep")
    state, metrics = trained("onestep")
    whole_state, whole = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    assert set(whole) == set(metrics)
    for k in metrics:
        assert whole[k].shape == metrics[k].shape == (config.steps,), k
        np.testing.assert_allclose(whole[k], metrics[k], rtol=1e-5, atol=1e-6, equal_nan=True, err_msg=k)
    for a, b in zip(jax.tree.leaves(whole_state.sac), jax.tree.leaves(state.sac)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


K_ABOVE_ENVS = ("vae_update_every=8", "gradient_steps=0")  # one run for two paths


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_vae_learns_when_k_exceeds_the_parallel_throws():
    """The paper preset's path: one plane per step, a VAE step every k > envs throws."""
    config, _, trainer = tiny("multistep", *K_ABOVE_ENVS)
    state, metrics = trained("multistep", *K_ABOVE_ENVS)
    assert config.vae_update_every > config.envs
    assert int(state.vae_updates) == config.throws // 8 > 0
    assert np.isfinite(metrics["vae_loss"]).sum() == config.throws // 8
    start = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    assert any(
        not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state.vae.params), jax.tree.leaves(start.vae.params))
    )


@reads_run("multistep")
def test_multistep_history_fills_throw_by_throw_and_resets():
    config, _, _ = tiny("multistep")
    _, metrics = trained("multistep")
    episode = config.episode_throws
    np.testing.assert_array_equal(metrics["throw_number"], np.arange(config.steps) % episode + 1)
    np.testing.assert_array_equal(metrics["history_filled"], np.arange(config.steps) % episode)


@reads_run("multistep")
def test_multistep_replay_histories_are_the_episodes_earlier_throws():
    config, _, _ = tiny("multistep")
    state, _ = trained("multistep")
    B, episode, n = config.envs, config.episode_throws, config.history
    history = np.asarray(state.replay.history)
    for i in range(config.throws):
        step, env = divmod(i, B)
        t = step % episode  # throw number within the episode
        earlier = [(step - t + k) * B + env for k in range(t)][-n:]
        expected = [-1] * (n - len(earlier)) + earlier
        np.testing.assert_array_equal(history[i % state.replay.capacity], expected, err_msg=f"throw {i}")


@reads_run("onestep")
def test_onestep_plane_store_holds_each_throw_once_oldest_first():
    config, _, _ = tiny("onestep")
    state, _ = trained("onestep")
    store = np.asarray(state.plane_store)
    held = store[store >= 0]
    assert len(held) >= config.history and len(set(held.tolist())) == len(held)
    assert held.max() >= config.throws - config.envs  # the last step's throws are in the store
    for row in store:
        ids = row[row >= 0]
        assert np.all(np.diff(ids) > 0) and np.all(row[: len(row) - len(ids)] == rb.MISSING)


@reads_run("multistep")
def test_vmapped_seeds_match_single_seeds():
    config, _, trainer = tiny("multistep")
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    batched = jax.jit(jax.vmap(trainer.chunk))(jax.jit(jax.vmap(trainer.init))(keys))[1]
    for i in range(2):  # the single-seed programs are those the other tests compiled
        single = jax.jit(trainer.chunk)(jax.jit(trainer.init)(keys[i]))[1]
        np.testing.assert_allclose(batched["reward"][i], single["reward"], rtol=1e-4, atol=1e-5)
    assert not np.allclose(batched["reward"][0], batched["reward"][1])


@reads_run("onestep")
def test_same_seed_same_result_from_independently_built_programs():
    config = override(preset("tiny", "onestep"), [])
    a, b = (make_train(config, build_fleets(config)[0]) for _ in range(2))
    ma = jax.jit(a.chunk)(jax.jit(a.init)(jax.random.PRNGKey(1)))[1]
    mb = jax.jit(b.chunk)(jax.jit(b.init)(jax.random.PRNGKey(1)))[1]
    for k in ma:
        np.testing.assert_array_equal(ma[k], mb[k])


def _reference_evaluation(state, fleet, config, rng):
    """Plain loop: each episode's previous trajectories kept in a Python list, encoded one by one."""
    tasks = learner.evaluation_tasks(config, fleet.num_designs, rng)
    E, n = tasks.design.shape[0], config.history
    previous = [[] for _ in range(E)]
    fly = jax.jit(lambda a, launch, target: learner.fly(fleet, tasks.design, a, launch, target, config))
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
    assert got.shape == (config.eval_episodes, config.history + 1)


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
    config = _config("multistep", eval_episodes=6, eval_designs=3)
    tasks = learner.evaluation_tasks(config, 3, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(tasks.design, [0, 1, 2, 0, 1, 2])
    assert tasks.target.shape == (3, 6, 3) and tasks.launch.shape == (3, 6, 3)
    assert len({tuple(np.round(t, 6)) for t in np.asarray(tasks.target).reshape(-1, 3)}) == 18


def test_evaluation_tasks_of_a_large_training_pool_take_its_first_eval_designs():
    """A pool of more designs than episodes (design_draw=fresh) still evaluates eval_episodes."""
    config = _config("multistep", eval_episodes=6, eval_designs=3)
    tasks = learner.evaluation_tasks(config, 4096, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(tasks.design, [0, 1, 2, 0, 1, 2])
    smaller = learner.evaluation_tasks(config, 2, jax.random.PRNGKey(0))  # fewer designs: each more often
    np.testing.assert_array_equal(smaller.design, [0, 1, 0, 1, 0, 1])


# --- paths -----------------------------------------------------------------------------------------


@reads_run("onestep", "history=0")
def test_history_zero_trains_and_evaluates():
    """The paper's n = 0 row: no latents in the state, one throw per evaluation episode."""
    config, fleets, trainer = tiny("onestep", "history=0")
    state, metrics = trained("onestep", "history=0")
    assert learner.obs_dim(config) == task.TASK_FEATURES and state.replay.history.shape[1] == 0
    assert np.isfinite(metrics["critic_loss"][-1])
    rewards = np.asarray(jax.jit(trainer.evaluate)(state, fleets[1], jax.random.PRNGKey(0)))
    assert rewards.shape == (config.eval_episodes, 1) and np.all(np.isfinite(rewards))
    # Nothing reads the VAE, so it is never trained: it ends as it started.
    start = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    for a, b in zip(jax.tree.leaves(state.vae), jax.tree.leaves(start.vae)):
        np.testing.assert_array_equal(a, b)
    assert int(state.vae_updates) == 0 and np.all(np.isnan(metrics["vae_loss"]))


@reads_run("onestep", "history=0")
def test_a_miss_critic_regresses_each_throws_miss_vector():
    """``critic=miss``: the critics predict three numbers, the batch's outcomes are the misses its
    rewards are minus the length of (a stored throw's per-step miss, a relabelled one's path
    distance: centimetres apart), and the SAC steps learn from them. On the replay of the n = 0
    run (its programs compiled already); a whole run trains under make smoke (tuning's test)."""
    config, fleets, trainer = tiny("onestep", "history=0")
    state, _ = trained("onestep", "history=0")
    miss = override(config, ["critic=miss", "relabel=0.5"])
    agent = sac.init(jax.random.PRNGKey(3), learner.obs_dim(miss), learner.ACTION_DIM, miss.sac, learner.MISS_DIM)
    after, metrics = jax.jit(functools.partial(learner.sac_updates, config=miss))(
        state.replace(sac=agent), jax.random.PRNGKey(1)
    )
    assert jax.tree.leaves(after.sac.critic)[-1].shape[-1] == learner.MISS_DIM
    assert all(np.isfinite(float(v)) for v in metrics.values()) and float(metrics["q"]) < 0  # Q is minus a length
    assert not np.array_equal(jax.tree.leaves(after.sac.actor)[0], jax.tree.leaves(agent.actor)[0])
    ids = rb.sample(state.replay, jax.random.PRNGKey(0), 256)
    batch = learner.sac_batch(state.vae, state.replay, ids, miss, rng=jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.linalg.norm(batch.outcome, axis=-1), -np.asarray(batch.reward), atol=0.05)
    assert np.abs(np.asarray(batch.outcome)).min(axis=0).max() < 1.0 and np.all(np.asarray(batch.outcome).std(0) > 0.1)
    value = learner.critic_value(miss)  # Q: minus the predicted miss's length
    np.testing.assert_allclose(value(batch.outcome), -np.linalg.norm(batch.outcome, axis=-1), rtol=1e-5, atol=1e-6)
    rewards = np.asarray(jax.jit(trainer.evaluate)(after, fleets[1], jax.random.PRNGKey(0)))  # the actor alone acts
    assert np.all(np.isfinite(rewards))


@pytest.mark.parametrize("identity", ["vae", "summary", "privileged", "none"])
@pytest.mark.parametrize("history", [0, 1, 5])
def test_the_vae_trains_exactly_when_the_states_read_its_latents(identity, history):
    config = _config("onestep", history=history, identity=identity)
    assert learner.trains_vae(config) == (identity == "vae" and history >= 1)


@reads_run("onestep")
@pytest.mark.parametrize("steps", [1, 2])  # 2: the tiny preset's, whose program the relabelling test compiles too
def test_sac_updates_take_g_steps_once_learning_starts(steps):
    """Every G >= 1 (the paper preset's G = 1 included) updates the agent once ``learning_starts``
    throws are held, and leaves it untouched before."""
    config, _, _ = tiny("onestep")
    state, _ = trained("onestep")
    config = override(config, [f"gradient_steps={steps}"])
    update = jax.jit(functools.partial(learner.sac_updates, config=config))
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
    start = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    for a, b in zip(jax.tree.leaves(state.sac), jax.tree.leaves(start.sac)):
        np.testing.assert_array_equal(a, b)
    assert np.all(np.isnan(metrics["critic_loss"])) and int(state.replay.count) == config.throws


@reads_run("multistep")
def test_a_pretrained_vae_is_where_training_starts():
    config, fleets, _ = tiny("multistep")
    pretrained = _vae(config)
    trainer = make_train(config, fleets[0], pretrained)
    start = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    for a, b in zip(jax.tree.leaves(start.vae), jax.tree.leaves(pretrained)):
        np.testing.assert_array_equal(a, b)
    fresh = jax.jit(tiny("multistep")[2].init)(jax.random.PRNGKey(0))
    assert not np.array_equal(np.asarray(fresh.vae.normalizer.mean), np.asarray(pretrained.normalizer.mean))


@reads_run("multistep")
def test_fleet_size_must_match_the_config():
    config, fleets, _ = tiny("multistep")
    with pytest.raises(ValueError, match="designs"):
        make_train(config, fleets[1])


def test_fresh_designs_walk_the_pool_one_episode_each():
    config = _config("multistep", designs=10, envs=4, design_draw="fresh")
    rounds = [np.asarray(learner.episode_designs(jax.random.PRNGKey(e), jnp.asarray(e), config)) for e in range(5)]
    np.testing.assert_array_equal(np.concatenate(rounds)[:10], np.arange(10))  # no design twice before the pool ends
    first = learner.new_envs(jax.random.PRNGKey(0), config)  # training's first round starts the walk
    np.testing.assert_array_equal(first.design, np.arange(config.envs))
    store = _config("multistep", designs=10, envs=4)
    drawn = np.asarray(learner.episode_designs(jax.random.PRNGKey(0), jnp.asarray(0), store))
    assert drawn.min() >= 0 and drawn.max() < 10


def test_fresh_design_mode_trains():
    config, _, _ = tiny("multistep", "design_draw=fresh", "designs=8")
    state, metrics = trained("multistep", "design_draw=fresh", "designs=8")
    rounds = config.steps // config.episode_throws
    np.testing.assert_array_equal(state.envs.design, (rounds * config.envs + np.arange(config.envs)) % 8)
    assert np.all(np.isfinite(metrics["reward"]))


def test_missing_and_overwritten_throws_have_zero_latents():
    config = _config("multistep")
    r, v = _replay(4, [[-1, -1]] * 6), _vae(config)  # capacity 4: ids 0, 1 overwritten
    z = np.asarray(learner.throw_features(v, *rb.lookup(r, jnp.array([[-1, 0], [1, 5], [3, 4]])), config))
    assert np.all(z[0] == 0) and np.all(z[1, 0] == 0)
    assert np.all(np.abs(z[1, 1]) > 0) and np.all(np.abs(z[2]) > 0)
    np.testing.assert_allclose(z[2], _encode_ids(v, r, [3, 4], config), rtol=1e-4, atol=1e-5)


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_training_planes_pass_the_design_filter():
    """design_filter > 0: the planes are the ones the filter kept, not the unfiltered draw."""
    from ppt.host import sample_plane_sets

    config = override(preset("tiny", "multistep"), ["design_filter=1.5", "filter_grid=(2, 3, 2)"])
    train, unseen, info = sample_plane_sets(config)
    assert train.vertices.shape[0] == config.designs and unseen.vertices.shape[0] == config.eval_designs
    assert info["train"]["candidates"] > info["train"]["accepted"] >= config.designs  # some were refused
    unfiltered = sample_plane_sets(override(config, ["design_filter=0"]))[0]
    assert not np.array_equal(np.asarray(train.vertices), np.asarray(unfiltered.vertices))


# --- identity and trajectory parts (the ablations) -------------------------------------------------


def _plain_summary(ids, r, config):
    """NumPy reference: per id its first point's velocity, the x, y of its last valid point and
    valid points x the record interval."""
    interval = config.flight.record_every(config.physics.timestep) * config.physics.timestep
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
    assert not learner.uses_latent_table(config)
    batch = jax.jit(lambda r, ids: learner.sac_batch(v, r, ids, config))(r, ids)
    assert batch.obs.shape == (4, learner.obs_dim(config)) == (4, task.TASK_FEATURES + 2 * task.SUMMARY_FEATURES)
    for row, i in enumerate(np.asarray(ids)):
        history = EPISODE_HISTORIES[i]
        next_history = [*history[1:], int(i)] if setting == "multistep" else history
        got = np.asarray(batch.obs[row, task.TASK_FEATURES :]).reshape(2, -1)
        np.testing.assert_allclose(got, _plain_summary(history, r, config), rtol=1e-6)
        got_next = np.asarray(batch.next_obs[row, task.TASK_FEATURES :]).reshape(2, -1)
        np.testing.assert_allclose(got_next, _plain_summary(next_history, r, config), rtol=1e-6)
    np.testing.assert_array_equal(batch.weight, [0.0, 1.0, 1.0, 1.0])  # throw 2 refers to the lost 0 and 1
    acting = np.asarray(learner.throw_features(v, *rb.lookup(r, jnp.array([[-1, 0], [4, 5]])), config))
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


def _plain_parameters(vertices, config):
    low, high = (np.asarray(b) for b in config.ranges.bounds())
    free = high > low
    return ((np.asarray(vertices, np.float64) - (low + high) / 2) / np.where(free, (high - low) / 2, 1))[..., free]


def test_privileged_states_carry_the_design_parameters_in_training_and_evaluation(monkeypatch):
    config, fleets, trainer = tiny("multistep", "identity=privileged")
    seen = []

    def act(agent, obs, rng, sac_config):  # what the agent is shown, in training and in evaluation
        jax.debug.callback(lambda o: seen.append(np.asarray(o)), obs)
        return jnp.zeros((obs.shape[0], learner.ACTION_DIM))

    monkeypatch.setattr(learner, "fly", lambda fleet, design, *_, **__: _stub_flight(design, config))
    monkeypatch.setattr(sac, "act", act)
    P = int(np.sum(np.asarray(config.ranges.bounds()[1]) > np.asarray(config.ranges.bounds()[0])))
    assert learner.obs_dim(config) == task.TASK_FEATURES + P and P == 16  # B, B', C, C' (x, y, z); M, M' (x, y)

    state = jax.jit(make_train(config, fleets[0]).init)(jax.random.PRNGKey(0))
    state = state.replace(replay=state.replay.replace(count=jnp.asarray(config.learning_starts)))  # the policy acts
    after, _ = jax.jit(lambda s, k: learner.env_step(s, fleets[0], k, config))(state, jax.random.PRNGKey(1))
    expected = _plain_parameters(fleets[0].vertices[np.asarray(state.envs.design)], config)
    (obs,) = seen
    np.testing.assert_allclose(obs[:, task.TASK_FEATURES :], expected, rtol=1e-5, atol=1e-6)
    stored = np.asarray(after.replay.task)[config.learning_starts % config.replay_capacity :][: config.envs]
    np.testing.assert_array_equal(stored, obs)  # SAC learns from the states the agent acted on
    ids = jnp.arange(config.envs, dtype=jnp.int32) + config.learning_starts
    batch = jax.jit(lambda s: learner.sac_batch(s.vae, s.replay, ids, config))(after)
    np.testing.assert_array_equal(batch.obs, obs)

    seen.clear()
    tasks = learner.evaluation_tasks(config, fleets[1].num_designs, jax.random.PRNGKey(2))
    jax.jit(lambda s: learner.evaluation_flights(s, fleets[1], tasks, config))(state)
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
    them held: when it acts, when it evaluates and when SAC learns; the replay keeps the true design
    for the estimator to learn from, and none of it reaches the agent."""
    config, fleets, trainer = tiny(setting, "identity=estimate")
    state, _ = trained(setting, "identity=estimate")
    P = learner.task_dim(config) - task.TASK_FEATURES
    assert P == 16 and learner.obs_dim(config) == task.TASK_FEATURES + P + 1

    def expected(reader, replay, features, history):
        trajectory, mask, held = rb.lookup(replay, history)
        guess = estimator.estimate(reader, trajectory, mask, held, config.estimator)
        share = np.asarray(held).mean(-1, keepdims=True)
        return np.concatenate([np.asarray(features)[:, : task.TASK_FEATURES], np.asarray(guess), share], -1)

    seen = []

    def act(agent, obs, rng, sac_config):
        jax.debug.callback(lambda o: seen.append(np.asarray(o)), obs)
        return jnp.zeros((obs.shape[0], learner.ACTION_DIM))

    monkeypatch.setattr(sac, "act", act)
    step = jax.jit(lambda s, k: learner.env_step(s, fleets[0], k, config)[0])
    state = step(step(state, jax.random.PRNGKey(10)), jax.random.PRNGKey(11))  # multistep: two throws into episodes
    after = step(state, jax.random.PRNGKey(1))
    history = learner.acting_history(state, config)
    features = learner.state_task(fleets[0], state.envs.design, state.envs.launch, state.envs.target, config)
    obs = seen[-1]
    np.testing.assert_allclose(obs, expected(state.estimator, state.replay, features, history), rtol=1e-5, atol=1e-6)
    assert obs[:, -1].mean() > 0 and np.abs(obs[:, task.TASK_FEATURES : -1]).max() > 0
    true = _plain_parameters(fleets[0].vertices[np.asarray(state.envs.design)], config)
    assert not np.allclose(obs[:, task.TASK_FEATURES : -1], true, atol=0.05)  # an estimate, not the design
    slots = (np.asarray(state.replay.count) + np.arange(config.envs)) % config.replay_capacity
    np.testing.assert_allclose(np.asarray(after.replay.task)[slots, task.TASK_FEATURES :], true, rtol=1e-5, atol=1e-6)

    ids = jnp.arange(config.envs, dtype=jnp.int32) + after.replay.count - config.envs
    batch = jax.jit(lambda s: learner.sac_batch(s.vae, s.replay, ids, config, estimator_state=s.estimator))(after)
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
    tasks = learner.evaluation_tasks(config, fleets[1].num_designs, jax.random.PRNGKey(2))
    jax.jit(lambda s: learner.evaluation_flights(s, fleets[1], tasks, config))(state)
    assert len(seen) == config.history + 1
    np.testing.assert_allclose(
        [o[:, -1].mean() for o in seen], np.arange(config.history + 1) / config.history, rtol=1e-6
    )


@reads_run("onestep", "identity=estimate")
def test_the_estimator_learns_each_sac_step_from_the_stored_designs():
    """Each of the G gradient steps gives the estimator one Adam step, on the sampled states'
    histories against their designs."""
    config, _, _ = tiny("onestep", "identity=estimate")
    state, metrics = trained("onestep", "identity=estimate")
    adam_steps = lambda s: int(optax.tree_utils.tree_get(s.estimator.opt_state, "count"))  # noqa: E731
    updated = np.sum(np.isfinite(metrics["critic_loss"])) * config.gradient_steps
    assert adam_steps(state) == updated > 0
    np.testing.assert_array_equal(np.isnan(metrics["estimator_loss"]), np.isnan(metrics["critic_loss"]))
    after, m = jax.jit(functools.partial(learner.sac_updates, config=config))(state, jax.random.PRNGKey(1))
    assert adam_steps(after) == adam_steps(state) + config.gradient_steps and np.isfinite(float(m["estimator_loss"]))

    ids = jnp.arange(8, dtype=jnp.int32)
    new, loss = learner.estimator_update(state.estimator, state.replay, ids, config)
    history = state.replay.history[ids]
    trajectory, mask, held = rb.lookup(state.replay, history)
    true = state.replay.task[ids, task.TASK_FEATURES :]  # each state's design (the test above)
    weight = learner.fresh_weight(history, held)
    want, m = estimator.update(state.estimator, trajectory, mask, held, true, weight, config.estimator)
    np.testing.assert_allclose(float(loss), float(m["loss"]), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(want.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@reads_run("onestep", "identity=estimate")
def test_evaluate_estimates_scores_each_evaluation_states_estimate_against_its_design(monkeypatch):
    config, fleets, _ = tiny("onestep", "identity=estimate")
    state, _ = trained("onestep", "identity=estimate")
    rng = jax.random.PRNGKey(2)
    rewards, errors = (np.asarray(x) for x in learner.evaluate_estimates(state, fleets[1], rng, config))
    assert errors.shape == (config.eval_episodes, config.history + 1) and np.all(errors > 0)
    np.testing.assert_array_equal(rewards, learner.evaluate(state, fleets[1], rng, config))  # the same flights
    tasks = learner.evaluation_tasks(config, fleets[1].num_designs, rng)
    true = _plain_parameters(fleets[1].vertices[np.asarray(tasks.design)], config)  # (E, P)
    monkeypatch.setattr(estimator, "estimate", lambda s, t, m, held, c: jnp.zeros((*held.shape[:-1], 16)))
    zero = np.asarray(learner.evaluate_estimates(state, fleets[1], rng, config)[1])  # estimate 0: the design's error
    np.testing.assert_allclose(zero, np.repeat((true**2).mean(-1, keepdims=True), config.history + 1, 1), rtol=1e-5)
    with pytest.raises(ValueError, match="no estimate"):
        learner.evaluate_estimates(state, fleets[1], rng, override(config, ["identity=privileged"]))


@reads_run("onestep", "identity=estimate")
def test_a_checkpoint_of_an_estimate_run_continues_it_exactly(tmp_path):
    """The estimator learns inside the train state, so its checkpoint holds it: the run continues
    from the loaded state as from the one saved."""
    config, _, trainer = tiny("onestep", "identity=estimate")
    state, _ = trained("onestep", "identity=estimate")
    like = jax.jit(trainer.init)(jax.random.PRNGKey(5))
    loaded = checkpoint.load(checkpoint.save(tmp_path / "state", state), like)
    chunk = jax.jit(trainer.chunk)
    (a, ma), (b, mb) = chunk(state), chunk(loaded)
    for x, y in zip(jax.tree.leaves((a.estimator, ma)), jax.tree.leaves((b.estimator, mb))):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(jax.tree.leaves(a.estimator.params)[0], jax.tree.leaves(like.estimator.params)[0])


def test_the_latent_table_and_the_encoded_states_see_only_the_vaes_parts():
    config = _config("multistep", **{"vae.parts": "position"})
    r, v = _replay(16, EPISODE_HISTORIES), _vae(config)
    moved = r.replace(trajectory=r.trajectory.at[..., 3:].set(7.0))  # velocities and orientations
    shifted = r.replace(trajectory=r.trajectory.at[..., :3].add(1.0))  # positions
    ids = jnp.array([1, 2, 4, 5], jnp.int32)
    table = jax.jit(lambda r: learner.latent_table(v, r, config))
    obs = jax.jit(lambda r: learner.sac_batch(v, r, ids, config).obs)
    np.testing.assert_array_equal(table(moved), table(r))
    np.testing.assert_array_equal(obs(moved), obs(r))
    assert np.abs(np.asarray(obs(r)[:, task.TASK_FEATURES :])).sum() > 0
    assert not np.allclose(table(shifted), table(r)) and not np.allclose(obs(shifted), obs(r))


# Computed with the code before identity and vae.parts existed, for the same seeds: the latents at 0461b1e,
# the runs at d01beec (the design ranges of d9f0a86 changed the tiny run's planes, and so its sums).
REGRESSION_LATENTS = {"onestep": (2.5162676, 52.9813493, 2.5162676, 52.9813493),
                      "multistep": (2.5162676, 52.9813493, 3.6930479, 65.8643263)}  # fmt: skip
REGRESSION_RUNS = {  # nansum over the tiny run's steps
    "onestep": {"miss": 10.072212219238281, "critic_loss": 36.28370666503906, "vae_loss": 258.82806396484375,
                "actor_loss": -0.8868049383163452},
    "multistep": {"miss": 63.074989318847656, "critic_loss": 235.00314331054688, "vae_loss": 1959.927001953125,
                  "actor_loss": -9.103113174438477},
}  # fmt: skip


@pytest.mark.parametrize("setting", RUN_SETTINGS)
def test_the_vae_identity_on_all_parts_is_the_code_before_the_ablations(setting):
    config = _config(setting)
    assert (config.identity, config.vae.parts) == ("vae", "all")
    r, v = _replay(16, EPISODE_HISTORIES), _vae(config)
    batch = jax.jit(lambda r: learner.sac_batch(v, r, jnp.array([0, 1, 2, 4, 5], jnp.int32), config))(r)
    digest = []
    for obs in (batch.obs, batch.next_obs):
        z = np.asarray(obs, np.float64)[:, task.TASK_FEATURES :].ravel()
        digest += [z.sum(), (z * np.arange(1, z.size + 1)).sum()]
    np.testing.assert_allclose(digest, REGRESSION_LATENTS[setting], rtol=1e-5)
    np.testing.assert_array_equal(batch.weight, 1.0)
    _, metrics = trained(setting)
    got = {k: float(np.nansum(metrics[k])) for k in REGRESSION_RUNS[setting]}
    np.testing.assert_allclose(list(got.values()), list(REGRESSION_RUNS[setting].values()), rtol=1e-5)


# --- the estimator's simulated practice ----------------------------------------------------------

SIMULATED = ("identity=estimate", "estimator.source=simulated", "estimator.histories=8", "estimator.updates=2")


def test_simulated_histories_are_the_throws_fly_makes():
    config, fleets, _ = tiny("onestep", "identity=estimate")
    design = jnp.array([0, 1, 1], jnp.int32)
    action = jax.random.uniform(jax.random.PRNGKey(0), (3, config.history, 3), minval=-1, maxval=1)
    rng = jax.random.PRNGKey(1)
    trajectory, mask = learner.simulated_histories(fleets[0], design, action, rng, config)
    assert trajectory.shape[:2] == mask.shape[:2] == (3, config.history)
    l_rng, t_rng = jax.random.split(rng)
    launch = task.sample_launches(l_rng, 3 * config.history, config.task)
    target = task.sample_targets(t_rng, 3 * config.history, config.task)
    flight = learner.fly(fleets[0], jnp.repeat(design, config.history), action.reshape(-1, 3), launch, target, config)
    np.testing.assert_array_equal(trajectory.reshape(flight.trajectory.shape), flight.trajectory)
    np.testing.assert_array_equal(mask.reshape(flight.mask.shape), flight.mask)
    assert not np.allclose(trajectory[1, 0], trajectory[1, 1])  # another launch, another flight


def test_held_prefix_holds_the_first_k_throws_for_every_k():
    held = np.asarray(learner.held_prefix(jax.random.PRNGKey(0), 4000, 5))
    k = held.sum(axis=1)
    np.testing.assert_array_equal(held, np.arange(5)[None] < k[:, None])  # a prefix
    np.testing.assert_array_equal(np.unique(k), np.arange(6))  # from no history to a full one
    assert np.all(np.abs(np.bincount(k) / 4000 - 1 / 6) < 0.03)


def test_replayed_actions_are_the_agents_once_it_has_thrown():
    config = _config("onestep")
    empty = learner.new_replay(16, config)
    uniform = np.asarray(learner.replayed_actions(empty, jax.random.PRNGKey(0), (500, 2)))
    assert uniform.shape == (500, 2, 3) and np.all(np.abs(uniform) <= 1) and uniform.std() > 0.5
    stored = jnp.array([[0.1, 0.2, 0.3], [-0.4, 0.5, -0.6], [0.7, -0.8, 0.9]], jnp.float32)
    held = empty.replace(action=empty.action.at[:3].set(stored), count=jnp.asarray(3, empty.count.dtype))
    drawn = np.asarray(learner.replayed_actions(held, jax.random.PRNGKey(0), (500, 2))).reshape(-1, 3)
    picked = np.argmin(np.abs(drawn[:, None] - np.asarray(stored)[None]).sum(-1), axis=1)
    np.testing.assert_allclose(drawn, np.asarray(stored)[picked])  # only held actions
    assert set(picked) == {0, 1, 2}


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_estimator_practice_regresses_the_designs_of_new_throws():
    """Each practice step simulates new histories of random training designs and takes one Adam
    step against those designs' parameters; with ``source=simulated`` a training step practises
    ``updates`` times and the SAC steps leave the estimator alone."""
    config, fleets, _ = tiny("onestep", *SIMULATED)
    state, metrics = trained("onestep", *SIMULATED)
    adam_steps = int(optax.tree_utils.tree_get(state.estimator.opt_state, "count"))
    assert np.sum(np.isfinite(metrics["critic_loss"])) > 0  # SAC stepped, and gave the estimator no step:
    assert adam_steps == config.steps * config.estimator.updates  # from the first step, SAC or not
    assert np.all(np.isfinite(metrics["estimator_loss"])) and "estimator_loss" not in learner.update_metrics(config)

    rng, H, n = jax.random.PRNGKey(3), config.estimator.histories, config.history

    def rebuilt(reader, replay):
        d_rng, a_rng, h_rng, s_rng = jax.random.split(jax.random.split(rng, 1)[0], 4)
        design = jax.random.randint(d_rng, (H,), 0, fleets[0].num_designs)
        action = learner.replayed_actions(replay, a_rng, (H, n))
        trajectory, mask = learner.simulated_histories(fleets[0], design, action, s_rng, config)
        held = learner.held_prefix(h_rng, H, n)
        true = task.design_parameters(fleets[0].vertices[design], config.ranges)
        return design, true, estimator.update(reader, trajectory, mask, held, true, jnp.ones(H), config.estimator)

    practise = functools.partial(learner.estimator_practice, practice=fleets[0], updates=1, config=config)
    new, loss = jax.jit(lambda r, b: practise(r, replay=b, rng=rng))(state.estimator, state.replay)
    design, true, (want, m) = jax.jit(rebuilt)(state.estimator, state.replay)
    np.testing.assert_allclose(true, _plain_parameters(fleets[0].vertices[np.asarray(design)], config), rtol=1e-5)
    np.testing.assert_allclose(float(loss), float(m["loss"]), rtol=1e-4)
    for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(want.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    assert not np.array_equal(jax.tree.leaves(new.params)[0], jax.tree.leaves(state.estimator.params)[0])


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_the_estimator_practises_on_planes_of_its_own_before_the_first_throw():
    """``estimator.pretrain`` practice steps in ``init``, deterministic in its key; with
    ``estimator.designs`` > 0 on a fleet drawn for the estimator alone (``ppt.host.practice_fleet``),
    which ``make_train`` insists on."""
    from ppt.host import practice_fleet

    config = override(preset("tiny", "onestep"), [*SIMULATED, "estimator.pretrain=1", "estimator.designs=3"])
    fleets = tiny("onestep", *SIMULATED)[1]
    practice = practice_fleet(config)
    assert practice.num_designs == 3
    assert practice_fleet(override(config, ["identity=vae"])) is None
    with pytest.raises(ValueError, match="got none"):
        make_train(config, fleets[0])
    with pytest.raises(ValueError, match="ask for none"):
        make_train(override(config, ["estimator.designs=0"]), fleets[0], practice=practice)
    count = lambda reader: int(optax.tree_utils.tree_get(reader.opt_state, "count"))  # noqa: E731
    init = jax.jit(make_train(config, fleets[0], practice=practice).init)
    pretrained, again = init(jax.random.PRNGKey(0)).estimator, init(jax.random.PRNGKey(0)).estimator
    for a, b in zip(jax.tree.leaves(pretrained), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)
    unpractised = override(config, ["estimator.pretrain=0"])
    start = jax.jit(make_train(unpractised, fleets[0], practice=practice).init)(jax.random.PRNGKey(0))
    assert count(pretrained) == 1 and count(start.estimator) == 0
    key = jax.random.fold_in(jax.random.PRNGKey(0), 2)
    practise = jax.jit(functools.partial(learner.estimator_practice, updates=1, config=config))
    for planes, same in ((practice, True), (fleets[0], False)):
        want, _ = practise(start.estimator, planes, start.replay, key)
        close = np.concatenate([
            np.isclose(a, b, rtol=1e-4, atol=1e-6).ravel()
            for a, b in zip(jax.tree.leaves(pretrained.params), jax.tree.leaves(want.params))
        ])  # fmt: skip
        # Adam's first step is +-lr wherever the gradient is not nearly 0, so the two programs'
        # rounding flips the odd parameter whose gradient is (one in 10,000 on one CPU, none on another)
        assert (close.mean() > 0.999) == same, close.mean()


BANKED = ("identity=estimate", "estimator.source=bank", "estimator.histories=8", "estimator.throws=6")


def test_bank_histories_are_throws_of_one_plane_without_repeats():
    P, K, T, n = 5, 4, 3, 3
    ids = np.arange(P * K, dtype=np.float32).reshape(P, K)  # throw (p, k) is the number p * K + k throughout
    bank = learner.PracticeBank(
        trajectory=jnp.broadcast_to(jnp.asarray(ids)[:, :, None, None], (P, K, T, 2)),
        mask=jnp.ones((P, K, T), bool).at[:, :, -1].set(jnp.asarray(ids % 2 == 0)),
        action=jnp.broadcast_to(jnp.asarray(ids)[:, :, None], (P, K, 3)),
        target=jnp.arange(P, dtype=jnp.float32)[:, None] * jnp.ones((1, 2)),
    )
    picked = learner.bank_histories(bank, jax.random.PRNGKey(0), 400, n)
    trajectory, mask, action, target = (
        np.asarray(x) for x in (picked.trajectory, picked.mask, picked.action, picked.target)
    )
    throws = trajectory[:, :, 0, 0].astype(int)  # (H, n)
    plane = throws // K
    assert np.all(plane == plane[:, :1]) and np.all(target == plane[:, :1])  # one plane, its target
    np.testing.assert_array_equal(action[..., 2], throws)  # each throw's own action
    assert all(len(set(h)) == n for h in throws)  # no throw twice
    np.testing.assert_array_equal(mask[:, :, -1], throws % 2 == 0)  # each throw's own mask
    assert len(set(plane[:, 0])) == P and len({tuple(h) for h in throws}) > 100  # many planes, many orders


def test_the_estimator_practises_on_a_bank_of_throws():
    """``estimator.source=bank``: ``practice_source`` simulates ``estimator.throws`` random throws of
    each training plane once, and every practice step, from ``init``'s on, draws its histories from
    that bank."""
    from ppt.host import practice_source

    config = override(preset("tiny", "onestep"), list(BANKED))
    fleets = tiny("onestep", *SIMULATED)[1]
    bank = practice_source(config, fleets[0])
    assert isinstance(bank, learner.PracticeBank) and bank.trajectory.shape[:2] == (config.designs, 6)
    np.testing.assert_allclose(bank.target, _plain_parameters(fleets[0].vertices, config), rtol=1e-5)
    assert not np.allclose(bank.trajectory[0, 0], bank.trajectory[0, 1])  # six throws, not one six times
    with pytest.raises(ValueError, match="ask for a bank of"):
        make_train(config, fleets[0])
    with pytest.raises(ValueError, match="got a fleet"):
        make_train(config, fleets[0], practice=fleets[0])
    # the training step practises as with source=simulated (test above); here the bank in init
    state = jax.jit(make_train(override(config, ["estimator.pretrain=2"]), fleets[0], practice=bank).init)(
        jax.random.PRNGKey(0)
    )
    assert int(optax.tree_utils.tree_get(state.estimator.opt_state, "count")) == 2
    rng = jax.random.PRNGKey(4)
    new, loss = jax.jit(functools.partial(learner.estimator_practice, updates=1, config=config))(
        state.estimator, bank, state.replay, rng
    )
    d_rng, _, h_rng, _ = jax.random.split(jax.random.split(rng, 1)[0], 4)
    picked = learner.bank_histories(bank, d_rng, config.estimator.histories, config.history)
    trajectory, mask, target = picked.trajectory, picked.mask, picked.target
    held = learner.held_prefix(h_rng, config.estimator.histories, config.history)
    weight = jnp.ones(config.estimator.histories)
    want, m = estimator.update(state.estimator, trajectory, mask, held, target, weight, config.estimator)
    np.testing.assert_allclose(float(loss), float(m["loss"]), rtol=1e-4)
    for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(want.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


BANK_SHARE = (*BANKED, "critic=miss", "action_frame=target", "bank_share=0.25")


@pytest.mark.parametrize("frame, critic", [("target", "miss"), ("world", "reward")])
def test_bank_transitions_score_what_their_launch_flies_on_their_plane(frame, critic):
    """``bank_transitions``: a banked throw turned to a uniform yaw and aimed at a new target is
    scored as that launch, flown from that height at that target, really scores (to the record
    interval's chord); its pitch and speed are the bank's, its state a history of 0 to n throws.
    In the world frame the yaw is the world's and the state says the target's bearing; with the
    critic of Q there is no outcome to regress."""
    from ppt.host import bank_of_throws

    config = override(
        preset("tiny", "onestep"),
        [*BANK_SHARE, f"action_frame={frame}", f"critic={critic}", "flight.max_time=3.0", "flight.record_points=64"],
    )
    plane = build_fleets(config)[0].take(jnp.array([0]))  # one plane: every transition is of it
    bank = bank_of_throws(plane, config.estimator.throws, jax.random.PRNGKey(1), config)
    reader = estimator.init(
        jax.random.PRNGKey(2), bank.trajectory[0], bank.mask[0], bank.target.shape[-1], config.estimator
    )
    N = 64
    batch = jax.jit(functools.partial(learner.bank_transitions, count=N, config=config))(
        bank, reader, jax.random.PRNGKey(3)
    )
    obs, action = np.asarray(batch.obs), np.asarray(batch.action)
    h, d, direction = obs[:, 0], obs[:, 2], obs[:, 3:6]  # L1-normalized: rescaled to the distance
    launch = np.stack([0 * h, 0 * h, h], -1)
    target = launch + direction * (d / np.linalg.norm(direction, axis=-1))[:, None]
    np.testing.assert_allclose(target[:, 2], obs[:, 1], atol=1e-4)
    flight = learner.fly(plane, jnp.zeros(N, jnp.int32), batch.action, launch, target, config)
    np.testing.assert_allclose(
        -np.asarray(batch.reward), -np.asarray(task.reward(flight, task.task_features(launch, target))), atol=0.03
    )
    if frame == "world":
        assert np.ptp(np.arctan2(target[:, 0], target[:, 1])) > 0.5  # the world's bearings, not one
    if critic == "reward":
        assert batch.outcome is None
    else:
        miss = task.miss_vectors(flight.trajectory[..., :3], flight.mask, launch, target, config.action_frame)
        np.testing.assert_allclose(batch.outcome, miss, atol=0.03)
    assert np.ptp(-np.asarray(batch.reward)) > 1.0  # targets of the task's distribution, not one
    stored = {tuple(a) for a in np.asarray(bank.action[0][:, ::2]).round(5)}
    assert all(tuple(a) in stored for a in action[:, ::2].round(5))
    assert action[:, 1].min() < -0.5 and action[:, 1].max() > 0.5  # the yaw across the bounds
    held = np.unique((obs[:, -1] * config.history).round(3))
    np.testing.assert_array_equal(held, np.arange(config.history + 1))  # every history length
    assert np.all(np.asarray(batch.done)) and np.all(np.asarray(batch.weight) == 1)


def test_a_bank_transitions_history_is_other_throws_of_its_plane(monkeypatch):
    """The throw a banked transition scores and the throws its state reads are of one plane, the
    scored one not among them, none twice: each throw's number rides in its height, which the turn
    to a new heading leaves alone."""
    P, K, T = 5, 8, 4
    config = override(preset("tiny", "onestep"), [*BANK_SHARE, "history=3", "estimator.throws=8"])
    ids = np.arange(P * K, dtype=np.float32).reshape(P, K)
    trajectory = np.zeros((P, K, T, learner.TRAJECTORY_FEATURES), np.float32)
    trajectory[..., 2], trajectory[..., 4] = ids[:, :, None], 1.0  # height: the throw's number; flying along +y
    bank = learner.PracticeBank(
        jnp.asarray(trajectory), jnp.ones((P, K, T), bool), jnp.zeros((P, K, 3)), jnp.zeros((P, 2))
    )
    reader = estimator.init(jax.random.PRNGKey(0), bank.trajectory[0], bank.mask[0], 2, config.estimator)
    seen = {}
    real_state, real_distance = learner.estimated_state, task.path_distance
    monkeypatch.setattr(
        learner,
        "estimated_state",
        lambda r, f, tr, *a: seen.setdefault("history", tr) is None or real_state(r, f, tr, *a),
    )
    monkeypatch.setattr(
        task, "path_distance", lambda pts, *a: seen.setdefault("scored", pts) is None or real_distance(pts, *a)
    )
    learner.bank_transitions(bank, reader, jax.random.PRNGKey(1), 200, config)
    history = np.asarray(seen["history"])[:, :, 0, 2].astype(int)  # (N, n)
    scored = np.asarray(seen["scored"])[:, 0, 2].astype(int)  # (N,)
    assert history.shape == (200, config.history)
    assert np.all(history // K == (scored // K)[:, None])  # one plane
    assert not np.any(history == scored[:, None]) and all(len(set(h)) == config.history for h in history)
    assert len(set(scored // K)) == P


def test_bank_share_makes_that_share_of_every_sac_batch_from_the_bank(monkeypatch):
    """With ``bank_share`` each SAC step's batch is ``bank_rows`` bank transitions after the rest
    of the replay's; the run trains."""
    from ppt.host import practice_source

    config = override(preset("tiny", "onestep"), list(BANK_SHARE))
    fleets = build_fleets(config)
    bank = practice_source(config, fleets[0])
    seen = []
    real_update, real_bank = sac.update, learner.bank_transitions
    monkeypatch.setattr(sac, "update", lambda state, batch, *a: seen.append(batch) or real_update(state, batch, *a))
    monkeypatch.setattr(learner, "bank_transitions", lambda *a: seen.append(a[3]) or real_bank(*a))
    trainer = make_train(config, fleets[0], practice=bank)
    state, metrics = jax.jit(trainer.chunk)(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    count, batch = seen[0], seen[1]
    assert count == learner.bank_rows(config) == 2 and batch.obs.shape[0] == config.sac.batch_size
    assert np.all(np.isfinite(np.asarray(metrics["critic_loss"])[-1]))
    assert int(optax.tree_utils.tree_get(state.sac.critic_opt, "count")) == config.gradient_steps
    with pytest.raises(ValueError, match="pass it as practice"):
        learner.sac_updates(state, jax.random.PRNGKey(0), config)


@functools.cache
def _turned_throws():
    """Tiny planes thrown in the target frame at targets (6, 3), and the same throws at the
    targets turned 40 degrees about the vertical (``rotate``)."""
    config, fleets, _ = tiny("onestep", "action_frame=target")
    count = 6
    design = jnp.arange(count) % fleets[0].num_designs
    action = jax.random.uniform(jax.random.PRNGKey(0), (count, 3), minval=-0.8, maxval=0.8)
    launch = task.sample_launches(jax.random.PRNGKey(1), count, config.task)
    target = task.sample_targets(jax.random.PRNGKey(2), count, config.task)
    turn = np.radians(40.0)
    rotate = np.array([[np.cos(turn), -np.sin(turn), 0], [np.sin(turn), np.cos(turn), 0], [0, 0, 1]], np.float32)
    fly = jax.jit(functools.partial(learner.fly, config=config))  # one program (test_residual.py's too), not op by op
    one = fly(fleets[0], design, action, launch, target)
    other = fly(fleets[0], design, action, launch, target @ rotate.T)
    return config, action, launch, target, rotate, one, other


@reads_run("onestep", "action_frame=target")
def test_in_the_target_frame_a_throw_flies_the_world_throw_turned_by_the_bearing():
    config, action, launch, target, rotate, one, other = _turned_throws()
    world = dataclasses.replace(config, action_frame="world")
    framed = learner.launch_of(action, launch, target, config)
    turned = task.scale_action(action, config.task.bounds).at[:, 1].add(task.bearing(launch, target))
    as_world = launch_from_action(turned, launch, ActionBounds(yaw=(-180.0, 180.0)))  # past the bounds' 45
    np.testing.assert_allclose(framed.velocity, as_world.velocity, atol=1e-5)
    np.testing.assert_allclose(framed.quat, as_world.quat, atol=1e-6)
    # the same throw at the same target turned about the vertical: the same miss, the path turned
    np.testing.assert_allclose(other.min_distance, one.min_distance, atol=2e-3)
    np.testing.assert_allclose(other.landing_position, one.landing_position @ rotate.T, atol=1e-2)
    yaw = learner.frame_yaw(one.trajectory, launch, target, config)  # the launch reads back as its action
    np.testing.assert_allclose(yaw, action[:, 1], atol=1e-4)
    assert np.abs(np.asarray(learner.frame_yaw(one.trajectory, launch, target, world)) - action[:, 1]).max() > 0.05


@reads_run("onestep", "action_frame=target")
def test_a_stored_throw_tells_its_target_and_its_miss_vector_in_the_action_frame():
    config, action, launch, target, rotate, one, other = _turned_throws()
    world = dataclasses.replace(config, action_frame="world")
    for frame in (config, world):  # the target read back from what the replay stores
        features = task.task_features(launch, target, frame.action_frame)
        np.testing.assert_allclose(learner.stored_targets(features, action, one.trajectory, frame), target, atol=1e-4)
    framed = task.task_features(launch, target, "target")  # read as the world's, they lose the bearing
    assert np.abs(np.asarray(learner.stored_targets(framed, action, one.trajectory, world)) - target).max() > 0.1
    miss = np.asarray(task.miss_vectors(one.trajectory[..., :3], one.mask, launch, target, config.action_frame))
    np.testing.assert_allclose(
        np.linalg.norm(miss, axis=-1), task.path_distance(one.trajectory[..., :3], one.mask, target), rtol=1e-5
    )
    turned = task.miss_vectors(other.trajectory[..., :3], other.mask, launch, target @ rotate.T, config.action_frame)
    np.testing.assert_allclose(turned, miss, atol=5e-3)  # in the target frame a turned throw misses alike
    in_world = task.miss_vectors(one.trajectory[..., :3], one.mask, launch, target, world.action_frame)
    other_world = task.miss_vectors(
        other.trajectory[..., :3], other.mask, launch, target @ rotate.T, world.action_frame
    )
    np.testing.assert_allclose(other_world, np.asarray(in_world) @ rotate.T, atol=5e-3)  # in the world, turned
    assert np.abs(np.asarray(in_world) - miss).max() > 0.05


def test_target_frame_relabelling_turns_the_yaw_with_the_new_target():
    r, ends = _relabel_replay(count=512)
    config = _config("onestep", relabel=1.0, action_frame="target")
    rng = jax.random.PRNGKey(3)
    features, action, reward, _ = map(np.asarray, learner.relabel(r, jnp.arange(512), rng, config))
    launch, _ = _launch_and_target(features)
    target = np.asarray(task.sample_targets(jax.random.split(rng)[1], 512, config.task))
    kept = np.all(features == np.asarray(r.task), axis=-1)
    assert 0.02 < kept.mean() < 0.5  # some new targets lie too far round for any yaw in the bounds
    np.testing.assert_array_equal(action[kept], np.asarray(r.action)[kept])
    np.testing.assert_array_equal(action[:, [0, 2]], np.asarray(r.action)[:, [0, 2]])  # pitch and speed
    heading = np.degrees(np.arctan2(-(ends - launch)[:, 0], (ends - launch)[:, 1]))
    low, high = config.task.bounds.yaw
    flown = task.bearing(launch, target) + low + (action[:, 1] + 1) / 2 * (high - low)
    np.testing.assert_allclose(flown[~kept], heading[~kept], atol=1e-3)  # each launch as it flew
    assert np.all(np.abs(action[~kept, 1]) <= 1)
    np.testing.assert_allclose(features[~kept, :6], task.task_features(launch, target, "target")[~kept], rtol=1e-5)
    np.testing.assert_allclose(reward[~kept], -task.path_distance(r.trajectory[:, :, :3], r.mask, target)[~kept])


# --- the default learner: latents and an estimate, the bank, planning on the previous throws ----

# ppt.config.LEARNER at tiny sizes
LEARNER = (
    "identity=vae+estimate", "estimator.source=bank", "estimator.histories=8", "estimator.throws=6",
    "critic=miss", "action_frame=target", "bank_share=0.25", "relabel=0.9",
    "refine_steps=2", "residual_width=0.25", "fit_steps=2", "fit_prior=10",
)  # fmt: skip


@functools.cache
def trained_learner(setting: str):
    from ppt.host import practice_source

    config = override(preset("tiny", setting), list(LEARNER))
    fleets = build_fleets(config)
    bank = practice_source(config, fleets[0])
    trainer = make_train(config, fleets[0], practice=bank)
    state, metrics = run(trainer, config)
    return config, fleets, trainer, bank, state, metrics


def _reference_planned_evaluation(state, fleet, config, rng):
    """Plain loop over the episode: throw t's state and its fitted, refined and corrected launch
    read throws 1..t-1 of the episode alone, kept in Python lists, newest in the history's last slot."""
    from ppt.learn import residual

    tasks = learner.evaluation_tasks(config, fleet.num_designs, rng)
    E, n = tasks.design.shape[0], config.history
    kept = [[] for _ in range(E)]  # (trajectory, mask, action) of each episode's throws so far
    fly = jax.jit(lambda a, launch, target: learner.fly(fleet, tasks.design, a, launch, target, config))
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
        obs = learner.observe(state.vae, state.estimator, features, *previous[:3], config)
        action = sac.act(state.sac, obs, None, config.sac)
        obs = residual.fitted_states(state.sac, obs, previous, launch, target, action, config)
        action = sac.act(state.sac, obs, None, config.sac)
        correct = residual.correction(state.sac, obs, previous, launch, target, config)
        action = sac.refine_to_zero_outcome(state.sac, obs, action, config.sac, config.refine_steps, correction=correct)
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
    assert np.all(np.isfinite(got)) and got.shape == (config.eval_episodes, config.history + 1)


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_the_default_learners_state_holds_the_estimate_and_the_latents(setting):
    """``vae+estimate``: the task features, the estimator's reading of the history, the share held,
    then the VAE's latent of each previous throw; the VAE learns, the critics regress miss vectors
    on batches a quarter of which are the bank's."""
    config, fleets, trainer, bank, state, metrics = trained_learner(setting)
    n, L = config.history, config.vae.latent
    assert learner.obs_dim(config) == task.design_slice(config.ranges).stop + 1 + n * L
    assert state.vae_updates > 0 and np.isfinite(metrics["critic_loss"][-1])
    ids = jnp.arange(8, dtype=jnp.int32) + state.replay.count - 8
    batch = learner.sac_batch(state.vae, state.replay, ids, config, estimator_state=state.estimator)
    history = state.replay.history[ids % state.replay.capacity]
    trajectory, mask, available = rb.lookup(state.replay, history)
    guess = estimator.estimate(state.estimator, trajectory, mask, available, config.estimator)
    z = jnp.where(available[..., None], vae.encode(state.vae, trajectory, mask, config.vae)[0], 0.0)
    part = task.design_slice(config.ranges)
    np.testing.assert_allclose(batch.obs[:, part], guess, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batch.obs[:, part.stop], available.mean(-1), rtol=1e-6)
    np.testing.assert_allclose(batch.obs[:, part.stop + 1 :], z.reshape(8, n * L), rtol=1e-5, atol=1e-6)
    assert batch.outcome.shape == (8, 3)
    # a banked transition's latents are its plane's other throws, held in the history's last slots
    banked = learner.bank_transitions(bank, state.estimator, jax.random.PRNGKey(1), 64, config, state.vae)
    held = np.asarray(banked.obs[:, part.stop]) * n
    latents = np.asarray(banked.obs[:, part.stop + 1 :]).reshape(64, n, L)
    for k, row in zip(np.round(held).astype(int), latents):
        assert np.all(row[: n - k] == 0) and np.all(np.any(row[n - k :] != 0, axis=-1))
    assert len(set(np.round(held).astype(int))) > 1


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_the_presets_users_run_are_the_default_learner_and_paper_the_papers(setting):
    from ppt.config import LEARNER as DEFAULT

    for name in ("cpu", "fast"):
        config = preset(name, setting)
        for key, value in DEFAULT.items():
            if key != "estimator":
                assert getattr(config, key) == value, (name, key)
        assert config.estimates and learner.trains_vae(config) and config.estimator.source == "bank"
    paper = preset("paper", setting)
    assert (paper.identity, paper.critic, paper.action_frame, paper.relabel, paper.bank_share) == (
        "vae", "reward", "world", 0.0, 0.0
    )  # fmt: skip
    assert not (paper.refine_steps or paper.residual_width or paper.fit_steps)


def test_the_default_learner_without_history_learns_from_the_prior_estimate():
    """``history=0`` (the one-step n = 0 row): no throw to read, so the estimate is the prior's
    and the share held 0, not the NaN a mean over no throw gives; the critics learn."""
    from ppt.host import practice_source

    config = override(preset("tiny", "onestep"), [*LEARNER, "history=0", "learning_starts=4", "estimator.pretrain=2"])
    fleets = build_fleets(config)
    trainer = make_train(config, fleets[0], practice=practice_source(config, fleets[0]))
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    assert np.all(np.isfinite(metrics["critic_loss"])) and np.all(np.isfinite(metrics["estimator_loss"]))
    assert learner.obs_dim(config) == task.design_slice(config.ranges).stop + 1
    assert np.all(np.isfinite(jax.jit(trainer.evaluate)(state, fleets[1], jax.random.PRNGKey(1))))
