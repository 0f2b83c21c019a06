"""experiments/baselines.py: what it refuses, the per-throw evaluation it scores stable-baselines3's and
Brax's policies with (ppt's own evaluation of the same agent; the environments' observations; each
throw seeing its own episode's earlier throws only), the summary over seeds, and, where
stable-baselines3 is installed (``pip install -e '.[baselines]'``), tiny runs of the learners."""

import dataclasses
import functools
import importlib
import json
import math
import sys
import time
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np
import pytest

import ppt.envs  # noqa: F401  (registers the environments)
from ppt import checkpoint
from ppt.config import configure
from ppt.learn import observation, relabel, sac, updates
from ppt.learn.evaluation import EvalTasks, evaluation_flights
from ppt.learn.vae import VAEConfig
from tests.helpers import random_vae

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
baselines = importlib.import_module("baselines")

TINY = ["--preset", "tiny", "--search", "none"]  # the tiny preset: n = 5, a VAE of 4 latents, 8-point flights


@pytest.fixture(scope="module")
def tiny():
    """The tiny preset at n = 2 (3 throws an episode; 4 episodes on 2 unseen planes, each plane in two
    of them), an untrained VAE of its sizes and its first set of unseen planes."""
    config = configure("tiny", "onestep", ["history=2"])
    vae = random_vae(config.vae, config.flight.record_points)
    return config, vae, baselines.evaluation_sets(config, [config.evaluation.seed])[0]


@pytest.fixture(scope="module")
def vae_path(tmp_path_factory):
    """The tiny preset's VAE, saved as experiments/pretrain_vae.py saves one."""
    state = random_vae(VAEConfig(hidden=8, latent=4), 8)
    return str(checkpoint.save(tmp_path_factory.mktemp("vae") / "vae", state))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--learners", "sb3"], "sb3 see the latents of a frozen pretrained VAE at history=5: pass --vae-checkpoint"),
        (["--learners", "ppt", "sb3", "brax"], "sb3 and brax see the latents"),
        (["--vae-checkpoint", "/nonexistent/vae"], "no such checkpoint"),
        (["identity=privileged"], "identity=privileged"),
        (["--seeds", "0", "0"], "--seeds must be distinct"),
        (["--eval-seeds", "1", "2", "1"], "--eval-seeds must be distinct"),
        (["--budget-seconds", "0"], "must be > 0"),
        (["--max-throws", "0"], "--max-throws"),
        (["--torch-threads", "0"], "--torch-threads"),
        (["sac.learning_rat=1"], "unknown config key"),
        (["--learners", "brax", "history=0"], "more throws (8) than learning_starts (8)"),  # tiny: 8 throws
        (["--brax-evals", "1"], "--brax-evals"),
    ],
)
def test_refuses_what_the_learners_cannot_share_before_compiling(args, message, capsys):
    started = time.perf_counter()
    assert baselines.main([*TINY, *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1  # one line
    assert time.perf_counter() - started < 5  # refused before any plane is built or program compiled


def test_a_vae_of_other_sizes_is_refused_with_the_key_to_set(tmp_path, capsys):
    other = str(checkpoint.save(tmp_path / "vae", random_vae(VAEConfig(hidden=8, latent=6), 8)))
    assert baselines.main([*TINY, "--vae-checkpoint", other]) == 2
    assert "vae.latent=6" in capsys.readouterr().err


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_the_default_learner_is_compared(setting, vae_path):
    # ppt's default (critic=miss, identity=vae+estimate, n = 5) against SB3 and Brax on a frozen VAE.
    config = configure("cpu", setting, [])
    assert (config.critic, config.identity, config.history) == ("miss", "vae+estimate", 5)
    baselines.check_config(config, ["ppt", "sb3", "brax"], Path(vae_path))
    baselines.check_config(config, ["ppt"], None)  # ppt alone trains its own VAE
    baselines.check_config(dataclasses.replace(config, history=0), ["sb3"], None)  # n = 0: nothing to encode


def test_reached_is_the_first_point_at_or_below_the_threshold():
    curve = [{"seconds": s, "throws": t, "miss_mean": m} for s, t, m in [(1, 0, 3.0), (5, 64, 0.5), (9, 128, 0.4)]]
    assert baselines.reached(curve, 0.5) == {"seconds": 5, "throws": 64}
    assert baselines.reached(curve, 0.45) == {"seconds": 9, "throws": 128}
    assert baselines.reached(curve, 0.3) is None


def test_summary_times_each_threshold_per_seed_and_takes_the_median():
    def run(seed, points):
        curve = [{"seconds": s, "throws": t, "miss_mean": m} for s, t, m in points]
        return {"seed": seed, "curve": curve, "final": {"miss_mean": points[-1][2], "per_throw": [1.0, points[-1][2]]}}

    runs = [
        run(0, [(10, 0, 2.0), (20, 100, 0.3), (30, 200, 0.15)]),
        run(1, [(12, 0, 2.0), (40, 300, 0.19), (50, 400, 0.09)]),
        run(2, [(11, 0, 2.0), (60, 500, 0.35)]),
    ]
    got = baselines.summarize(runs)
    assert got["seeds"] == [0, 1, 2]
    paper, two, tenth = (got["reached"][k] for k in ("paper_n5", "0.2", "0.1"))
    assert paper["per_seed"] == [{"seconds": 20, "throws": 100}, {"seconds": 40, "throws": 300},
                                 {"seconds": 60, "throws": 500}]  # fmt: skip
    assert (paper["median_seconds"], paper["median_throws"], paper["seeds_reached"]) == (40, 300, 3)
    assert (two["median_seconds"], two["median_throws"], two["seeds_reached"]) == (40, 300, 2)  # one never: later
    assert tenth["per_seed"] == [None, {"seconds": 50, "throws": 400}, None]
    assert (tenth["median_seconds"], tenth["seeds_reached"]) == (None, 1)  # the median seed never got there
    final = got["final"]
    np.testing.assert_allclose(final["per_seed"], [0.15, 0.09, 0.35])
    finals = np.array([0.15, 0.09, 0.35])
    np.testing.assert_allclose([final["miss_mean"], final["miss_std_over_seeds"]], [finals.mean(), finals.std()])
    np.testing.assert_allclose(final["per_throw"], [1.0, finals.mean()])


def test_scores_keep_every_throw_per_set_and_average_the_last_over_sets():
    misses = {1: np.array([[3.0, 1.0], [5.0, 3.0]]), 2: np.array([[1.0, 0.0], [1.0, 4.0]])}
    got = baselines.scores(misses)
    assert got["sets"] == {"1": [4.0, 2.0], "2": [1.0, 2.0]}
    assert got["per_throw"] == [2.5, 2.0] and got["miss_mean"] == 2.0
    assert got["miss_std"] == pytest.approx(np.std([1.0, 3.0, 0.0, 4.0]))


def test_brax_trains_with_ppts_sizes():
    config = configure("cpu", "onestep", [])
    got = baselines.brax_settings(config, evals=7)
    per_step = (config.envs, config.gradient_steps, config.sac.batch_size)  # per step, as ppt's
    assert (got["num_envs"], got["grad_updates_per_step"], got["batch_size"]) == per_step == (64, 32, 256)
    assert (got["num_timesteps"], got["episode_length"], got["min_replay_size"]) == (config.throws, 1, 100)
    assert got["max_replay_size"] == config.throws and got["hidden_layer_sizes"] == (256, 256)
    assert (got["learning_rate"], got["discounting"], got["tau"]) == (1e-3, 0.99, 0.005)  # the cpu preset's
    assert got["num_eval_envs"] == config.evaluation.episodes and got["deterministic_eval"] and got["num_evals"] == 7
    multistep = configure("cpu", "multistep", [])
    assert baselines.brax_settings(multistep, 7)["episode_length"] == 6  # n + 1 throws of one plane


def test_stopwatch_leaves_out_paused_time():
    clock = baselines.Stopwatch()
    with clock.paused():
        time.sleep(0.2)
    assert clock.elapsed() < 0.1


def test_ppt_gradient_steps_count_from_learning_starts():
    config = configure("cpu", "onestep", [])  # 64 planes a step, 32 gradient steps, learning starts 100
    assert [baselines.ppt_updates(config, s) for s in (0, 1, 2, 3)] == [0, 0, 32, 64]


def test_policy_evaluation_is_ppts_evaluation_of_the_same_agent(tiny):
    # A paper-state agent of ppt (identity=vae, the world's frame, no planning) acts on what the
    # environments observe: scored by policy_misses it gets exactly ppt's own evaluation, throw by throw.
    config, vae, eval_set = tiny
    agent = jax.jit(sac.init, static_argnums=(1, 2, 3))(
        jax.random.PRNGKey(0), observation.obs_dim(config), relabel.ACTION_DIM, config.sac
    )
    # An evaluation reads only the agent and the VAE of a train state (no replay, no estimator): the rest stays empty.
    state = updates.TrainState(
        sac=agent, vae=vae, **dict.fromkeys(("replay", "plane_store", "envs", "rng", "step", "vae_updates"))
    )
    rewards, _, own_obs = jax.jit(functools.partial(evaluation_flights, config=config))(
        state, eval_set.fleet, eval_set.tasks
    )
    seen = []

    def act(obs):
        seen.append(obs)
        return np.asarray(sac.act(agent, obs, None, config.sac))

    misses = baselines.policy_misses(config, eval_set, vae, act)
    assert misses.shape == (config.evaluation.episodes, config.history + 1)
    np.testing.assert_allclose(np.stack(seen), own_obs, atol=1e-5)
    np.testing.assert_allclose(misses, -np.asarray(rewards).T, atol=1e-5)
    assert np.any(np.stack(seen)[1:, :, 6:] != 0) and np.all(np.stack(seen)[0, :, 6:] == 0)  # histories fill


def test_each_throw_sees_its_own_episodes_earlier_throws_only(tiny):
    # Another action for episode 0's second throw changes what episode 0 sees at its third throw and
    # nothing else: not its own second throw's state, not another episode's (episode 2 throws the same plane).
    config, vae, eval_set = tiny
    assert int(eval_set.tasks.design[0]) == int(eval_set.tasks.design[2])
    weights = np.random.default_rng(0).normal(0.0, 1.0, (observation.obs_dim(config), 3)) / 4

    def observed(changed: bool) -> tuple[np.ndarray, np.ndarray]:
        seen = []

        def act(obs):
            seen.append(obs.copy())
            action = np.tanh(obs @ weights)
            if changed and len(seen) == 2:
                action[0] = -action[0]
            return action

        misses = baselines.policy_misses(config, eval_set, vae, act)
        return np.stack(seen), misses

    (same, same_miss), (other, other_miss) = observed(False), observed(True)
    np.testing.assert_array_equal(other[:, 1:], same[:, 1:])  # the other episodes: unchanged throughout
    np.testing.assert_array_equal(other_miss[1:], same_miss[1:])
    np.testing.assert_array_equal(other[:2, 0], same[:2, 0])  # episode 0 before the change reaches its history
    assert not np.allclose(other[2, 0, 6:], same[2, 0, 6:])  # the third throw sees the second's new flight
    assert other_miss[0, 1] != same_miss[0, 1]


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_evaluation_observes_as_the_training_environment(setting, tiny):
    # The same plane, launches, targets and actions: the evaluation's states and misses are those the
    # environment gave (one-step: a store of one plane, so its episodes are that plane's throws in turn).
    config, vae, _ = tiny
    config = dataclasses.replace(config, designs=1) if setting == "onestep" else config
    env = gym.make(baselines.ENV_IDS[setting], config=config, vae_state=vae).unwrapped
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=3)
    shown, actions, rewards, throws = [obs], [], [], []
    for _ in range(config.history + 1):
        actions.append(rng.uniform(-1, 1, 3).astype(np.float32))
        obs, reward, done, _, _ = env.step(actions[-1])
        rewards.append(reward)
        throws.append(env.last_throw)
        if setting == "onestep":
            obs, _ = env.reset()
        shown.append(obs)
    assert done
    tasks = EvalTasks(
        design=np.array([throws[0]["design"]], np.int32),
        launch=np.stack([t["launch"] for t in throws])[:, None],
        target=np.stack([t["target"] for t in throws])[:, None],
    )
    eval_set = baselines.EvalSet(0, env.setup.fleet, None, tasks)
    seen = []

    def act(obs):
        seen.append(obs[0])
        return actions[len(seen) - 1][None]

    misses = baselines.policy_misses(config, eval_set, vae, act)
    np.testing.assert_allclose(np.stack(seen), np.stack(shown[:-1]), atol=1e-5)
    np.testing.assert_allclose(misses[0], -np.asarray(rewards), atol=1e-5)


def check_runs(entry: dict, seeds: list[int], eval_seeds: list[int], throws: int) -> None:
    """A learner's runs in the artefact: one per seed, curves from 0 throws on, scored on every set and throw."""
    assert [run["seed"] for run in entry["runs"]] == seeds and entry["summary"]["seeds"] == seeds
    for run in entry["runs"]:
        curve = run["curve"]
        assert curve[0]["throws"] == 0 and curve[-1]["throws"] == run["throws"]
        assert np.all(np.diff([p["seconds"] for p in curve]) > 0) and np.all(np.diff([p["throws"] for p in curve]) >= 0)
        assert all(math.isfinite(p["miss_mean"]) and p["miss_mean"] >= 0 for p in curve)
        assert set(run["final"]["sets"]) == {str(s) for s in eval_seeds}
        assert all(len(per_throw) == throws for per_throw in run["final"]["sets"].values())
    assert set(entry["summary"]["reached"]) == set(baselines.THRESHOLDS)


@pytest.mark.smoke  # SB3, torch and ppt's tiny programs, compiled cold: about a minute (make smoke)
def test_ppt_and_sb3_on_a_tiny_setting(tmp_path, vae_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "baselines.json"
    args = [*TINY, "history=2", "--vae-checkpoint", vae_path, "--seeds", "0", "1", "--eval-seeds", "1", "2",
            "--budget-seconds", "300", "--max-throws", "16", "--eval-every-seconds", "0.5", "--torch-threads", "1",
            "--json", str(out)]  # fmt: skip
    assert baselines.main(args) == 0
    result = json.loads(out.read_text())
    assert result["versions"]["stable-baselines3"] and result["evaluation"]["eval_seeds"] == [1, 2]
    assert set(result["learners"]) == {"ppt", "sb3"}
    for entry in result["learners"].values():
        check_runs(entry, [0, 1], [1, 2], 3)
    ppt, sb3 = result["learners"]["ppt"]["runs"][0], result["learners"]["sb3"]["runs"][0]
    assert ppt["throws"] == 8 and ppt["finished_run"] and ppt["final"] == ppt["curve"][-1]  # tiny's whole run
    assert sb3["throws"] == 16 and sb3["curve"][-1]["gradient_steps"] > 0  # stopped by --max-throws, after learning
    assert sb3["settings"]["learning_rate"] == 3e-4 and sb3["settings"]["ent_coef"] == "auto"  # SB3's defaults
    assert sb3["settings"]["torch_threads"] == 1 and sb3["settings"]["observation"] == [6 + 2 * 4]


@pytest.mark.smoke  # Brax's SAC and ppt's tiny programs, compiled cold: about a minute (make smoke)
def test_brax_on_a_tiny_setting(tmp_path, vae_path):
    out = tmp_path / "baselines.json"
    args = [*TINY, "history=2", "episodes=64", "--learners", "brax", "--vae-checkpoint", vae_path,
            "--brax-evals", "3", "--json", str(out)]  # fmt: skip
    assert baselines.main(args) == 0
    entry = json.loads(out.read_text())["learners"]["brax"]
    check_runs(entry, [0], [1], 3)
    run = entry["runs"][0]
    assert run["curve"][-1]["throws"] == run["throws"] == 64 and run["settings"]["num_envs"] == 4


def test_figures_are_drawn_from_the_committed_run(tmp_path):
    """The committed CPU comparison draws its two figures without running anything."""
    run = Path(__file__).parents[1] / "docs" / "baselines" / "cpu_onestep_n5.json"
    assert baselines.main(["--from-json", str(run), "--figures", str(tmp_path)]) == 0
    for name in ("miss_against_seconds.png", "miss_against_throws.png"):
        assert (tmp_path / name).stat().st_size > 10_000
