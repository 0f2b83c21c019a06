import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt import replay as rb
from ppt.config import override, preset
from ppt.learner import make_train, push_store
from ppt.train import build_fleets


@functools.cache
def tiny(setting: str, *overrides: str):
    config = override(preset("tiny", setting), list(overrides))
    fleets = build_fleets(config)
    return config, fleets, make_train(config, fleets[0])


@functools.cache
def trained(setting: str):
    config, fleets, trainer = tiny(setting)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    chunk = jax.jit(trainer.chunk)
    metrics = []
    for _ in range(config.chunks):
        state, m = chunk(state)
        metrics.append(jax.tree.map(np.asarray, m))
    return state, {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}


def _reference_push(store, design, ids):
    store = [list(row) for row in np.asarray(store)]
    for d, i in zip(np.asarray(design), np.asarray(ids)):
        store[d] = [*store[d][1:], int(i)]
    return np.array(store)


def test_plane_store_keeps_each_designs_last_throws_in_order():
    rng = np.random.default_rng(0)
    store = jnp.full((4, 3), rb.MISSING, jnp.int32)
    count = 0
    for batch in (1, 5, 2, 9, 3):
        design = jnp.asarray(rng.integers(0, 4, batch), jnp.int32)
        ids = jnp.arange(count, count + batch, dtype=jnp.int32)
        expected = _reference_push(store, design, ids)
        store = push_store(store, design, ids)
        np.testing.assert_array_equal(store, expected)
        count += batch


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_fused_step_runs_and_fills_replay(setting):
    config, _, _ = tiny(setting)
    state, metrics = trained(setting)
    assert int(state.step) == config.steps and int(state.replay.count) == config.throws
    assert np.all(np.isfinite(metrics["reward"])) and np.all(metrics["reward"] <= 0)
    learning = np.arange(1, config.steps + 1) * config.envs >= config.learning_starts
    assert np.all(np.isfinite(metrics["critic_loss"][learning])) and np.all(np.isnan(metrics["critic_loss"][~learning]))
    assert int(state.vae_updates) == config.throws // config.vae_update_every
    assert np.all(np.isfinite(metrics["vae_loss"]))


def test_multistep_history_fills_throw_by_throw_and_resets():
    config, _, _ = tiny("multistep")
    _, metrics = trained("multistep")
    episode = config.episode_throws
    np.testing.assert_array_equal(metrics["throw_number"], np.arange(config.steps) % episode + 1)
    np.testing.assert_array_equal(metrics["history_filled"], np.arange(config.steps) % episode)


def test_onestep_plane_store_holds_each_throw_once_oldest_first():
    config, _, trainer = tiny("onestep", "episodes=24")
    state = jax.jit(trainer.init)(jax.random.PRNGKey(3))
    for _ in range(config.chunks):
        state, _ = jax.jit(trainer.chunk)(state)
    store = np.asarray(state.plane_store)
    held = store[store >= 0]
    assert len(held) >= config.history and len(set(held.tolist())) == len(held)
    assert held.max() >= config.throws - config.envs  # the last step's throws are in the store
    for row in store:
        ids = row[row >= 0]
        assert np.all(np.diff(ids) > 0) and np.all(row[: len(row) - len(ids)] == rb.MISSING)


def test_vmapped_seeds_match_single_seeds():
    config, _, trainer = tiny("multistep")
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    _, batched = jax.jit(jax.vmap(trainer.train))(keys)
    for i in range(2):
        _, single = jax.jit(trainer.train)(keys[i])
        np.testing.assert_allclose(batched["reward"][i], single["reward"], rtol=1e-4, atol=1e-5)
    assert not np.allclose(batched["reward"][0], batched["reward"][1])


def test_same_seed_same_result():
    _, _, trainer = tiny("onestep")
    a = jax.jit(trainer.train)(jax.random.PRNGKey(1))[1]
    b = jax.jit(trainer.train)(jax.random.PRNGKey(1))[1]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_evaluation_has_one_column_per_throw_and_is_deterministic():
    config, fleets, trainer = tiny("multistep")
    state, _ = trained("multistep")
    evaluate = jax.jit(trainer.evaluate)
    r1 = np.asarray(evaluate(state, fleets[1], jax.random.PRNGKey(0)))
    r2 = np.asarray(evaluate(state, fleets[1], jax.random.PRNGKey(0)))
    assert r1.shape == (config.eval_episodes, config.history + 1)
    np.testing.assert_array_equal(r1, r2)
    assert np.all(np.isfinite(r1)) and np.all(r1 <= 0)
