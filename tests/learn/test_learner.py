"""``ppt.learn.learner``: the assembled program on the tiny preset: the fused step, ``train`` as init and
chunks, determinism, checkpoints, and the numbers of the code before the ablations."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt import checkpoint, oracle
from ppt.config import config_keys, override, preset
from ppt.host import build_fleets
from ppt.learn import observation, task, updates
from ppt.learn import replay as rb
from ppt.learn.learner import make_train
from tests.learn.helpers import (
    EPISODE_HISTORIES,
    K_ABOVE_ENVS,
    LEARNER,
    _config,
    _replay,
    _vae,
    reads_run,
    tiny,
    trained,
)

RUN_SETTINGS = [pytest.param(setting, marks=reads_run(setting)) for setting in ("onestep", "multistep")]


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
    whole_state, whole = jax.jit(trainer.train)(jax.random.PRNGKey(0), trainer.data)
    assert set(whole) == set(metrics)
    for k in metrics:
        assert whole[k].shape == metrics[k].shape == (config.steps,), k
        np.testing.assert_allclose(whole[k], metrics[k], rtol=1e-5, atol=1e-6, equal_nan=True, err_msg=k)
    for a, b in zip(jax.tree.leaves(whole_state.sac), jax.tree.leaves(state.sac)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_vae_learns_when_k_exceeds_the_parallel_throws():
    """The paper preset's path: one plane per step, a VAE step every k > envs throws."""
    config, _, trainer = tiny("multistep", *K_ABOVE_ENVS)
    state, metrics = trained("multistep", *K_ABOVE_ENVS)
    assert config.vae_update_every > config.envs
    assert int(state.vae_updates) == config.throws // 8 > 0
    assert np.isfinite(metrics["vae_loss"]).sum() == config.throws // 8
    start = jax.jit(trainer.init)(jax.random.PRNGKey(0), trainer.data)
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
    vmapped = lambda f: jax.jit(jax.vmap(f, in_axes=(0, None)))  # noqa: E731
    batched = vmapped(trainer.chunk)(vmapped(trainer.init)(keys, trainer.data), trainer.data)[1]
    for i in range(2):  # the single-seed programs are those the other tests compiled
        single = jax.jit(trainer.chunk)(jax.jit(trainer.init)(keys[i], trainer.data), trainer.data)[1]
        np.testing.assert_allclose(batched["reward"][i], single["reward"], rtol=1e-4, atol=1e-5)
    assert not np.allclose(batched["reward"][0], batched["reward"][1])


@reads_run("onestep")
def test_same_seed_same_result_from_independently_built_programs():
    config = override(preset("tiny", "onestep"), [])
    a, b = (make_train(config, build_fleets(config)[0]) for _ in range(2))
    ma = jax.jit(a.chunk)(jax.jit(a.init)(jax.random.PRNGKey(1), a.data), a.data)[1]
    mb = jax.jit(b.chunk)(jax.jit(b.init)(jax.random.PRNGKey(1), b.data), b.data)[1]
    for k in ma:
        np.testing.assert_array_equal(ma[k], mb[k])


@reads_run("onestep", "history=0")
def test_history_zero_trains_and_evaluates():
    """The paper's n = 0 row: no latents in the state, one throw per evaluation episode."""
    config, fleets, trainer = tiny("onestep", "history=0")
    state, metrics = trained("onestep", "history=0")
    assert observation.obs_dim(config) == task.TASK_FEATURES and state.replay.history.shape[1] == 0
    assert np.isfinite(metrics["critic_loss"][-1])
    rewards = np.asarray(jax.jit(trainer.evaluate)(state, fleets[1], jax.random.PRNGKey(0)))
    assert rewards.shape == (config.evaluation.episodes, 1) and np.all(np.isfinite(rewards))
    # Nothing reads the VAE, so it is never trained: it ends as it started.
    start = jax.jit(trainer.init)(jax.random.PRNGKey(0), trainer.data)
    for a, b in zip(jax.tree.leaves(state.vae), jax.tree.leaves(start.vae)):
        np.testing.assert_array_equal(a, b)
    assert int(state.vae_updates) == 0 and np.all(np.isnan(metrics["vae_loss"]))


@reads_run("multistep")
def test_a_pretrained_vae_is_where_training_starts():
    config, fleets, _ = tiny("multistep")
    pretrained = _vae(config)
    trainer = make_train(config, fleets[0], pretrained)
    start = jax.jit(trainer.init)(jax.random.PRNGKey(0), trainer.data)
    for a, b in zip(jax.tree.leaves(start.vae), jax.tree.leaves(pretrained)):
        np.testing.assert_array_equal(a, b)
    plain = tiny("multistep")[2]
    fresh = jax.jit(plain.init)(jax.random.PRNGKey(0), plain.data)
    assert not np.array_equal(np.asarray(fresh.vae.normalizer.mean), np.asarray(pretrained.normalizer.mean))


@reads_run("multistep")
def test_fleet_size_must_match_the_config():
    config, fleets, _ = tiny("multistep")
    with pytest.raises(ValueError, match="designs"):
        make_train(config, fleets[1])


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_training_planes_pass_the_design_filter(monkeypatch):
    """design_filter > 0: the planes are the ones the filter kept, not the unfiltered draw."""
    from ppt.host import sample_plane_sets

    monkeypatch.setattr(oracle, "usable_designs", functools.partial(oracle.usable_designs, grid=(2, 3, 2)))  # cheap
    config = override(preset("tiny", "multistep"), ["design_filter=1.5"])
    train, unseen, info = sample_plane_sets(config)
    assert train.vertices.shape[0] == config.designs and unseen.vertices.shape[0] == config.evaluation.designs
    assert info["train"]["candidates"] > info["train"]["accepted"] >= config.designs  # some were refused
    unfiltered = sample_plane_sets(override(config, ["design_filter=0"]))[0]
    assert not np.array_equal(np.asarray(train.vertices), np.asarray(unfiltered.vertices))


@reads_run("onestep", "identity=estimate")
def test_a_checkpoint_of_an_estimate_run_continues_it_exactly(tmp_path):
    """The estimator learns inside the train state, so its checkpoint holds it: the run continues
    from the loaded state as from the one saved."""
    config, _, trainer = tiny("onestep", "identity=estimate")
    state, _ = trained("onestep", "identity=estimate")
    like = jax.jit(trainer.init)(jax.random.PRNGKey(5), trainer.data)
    loaded = checkpoint.load(checkpoint.save(tmp_path / "state", state), like)
    chunk = jax.jit(trainer.chunk)
    (a, ma), (b, mb) = chunk(state, trainer.data), chunk(loaded, trainer.data)
    for x, y in zip(jax.tree.leaves((a.estimator, ma)), jax.tree.leaves((b.estimator, mb))):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(jax.tree.leaves(a.estimator.params)[0], jax.tree.leaves(like.estimator.params)[0])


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
    batch = jax.jit(lambda r: updates.sac_batch(v, r, jnp.array([0, 1, 2, 4, 5], jnp.int32), config))(r)
    digest = []
    for obs in (batch.obs, batch.next_obs):
        z = np.asarray(obs, np.float64)[:, task.TASK_FEATURES :].ravel()
        digest += [z.sum(), (z * np.arange(1, z.size + 1)).sum()]
    np.testing.assert_allclose(digest, REGRESSION_LATENTS[setting], rtol=1e-5)
    np.testing.assert_array_equal(batch.weight, 1.0)
    _, metrics = trained(setting)
    got = {k: float(np.nansum(metrics[k])) for k in REGRESSION_RUNS[setting]}
    np.testing.assert_allclose(list(got.values()), list(REGRESSION_RUNS[setting].values()), rtol=1e-5)


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_the_presets_users_run_are_the_default_learner_and_paper_the_papers(setting):
    from ppt.config import LEARNER as DEFAULT

    for name in ("cpu", "fast"):
        config = preset(name, setting)
        keys = config_keys(config)
        for key, value in config_keys(DEFAULT).items():
            if not key.startswith("estimator."):
                assert keys[key] == value, (name, key)
        assert config.estimates and updates.trains_vae(config) and config.estimator.designs > 0  # planes of its own
    paper = preset("paper", setting)
    assert (paper.identity, paper.critic, paper.action_frame, paper.relabel, paper.bank_share) == (
        "vae", "reward", "world", 0.0, 0.0
    )  # fmt: skip
    assert not (paper.planner.refine_steps or paper.planner.residual_width or paper.planner.fit_steps)


def test_the_default_learner_without_history_learns_from_the_prior_estimate():
    """``history=0`` (the one-step n = 0 row): no throw to read, so the estimate is the prior's
    and the share held 0, not the NaN a mean over no throw gives; the critics learn."""
    from ppt.host import practice_source

    config = override(preset("tiny", "onestep"), [*LEARNER, "history=0", "learning_starts=4", "estimator.pretrain=2"])
    fleets = build_fleets(config)
    trainer = make_train(config, fleets[0], practice=practice_source(config, fleets[0]))
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0), trainer.data)
    assert np.all(np.isfinite(metrics["critic_loss"])) and np.all(np.isfinite(metrics["estimator_loss"]))
    assert observation.obs_dim(config) == task.design_slice(config.ranges).stop + 1
    assert np.all(np.isfinite(jax.jit(trainer.evaluate)(state, fleets[1], jax.random.PRNGKey(1))))
