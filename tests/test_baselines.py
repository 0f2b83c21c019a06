"""experiments/baselines.py: what it refuses, the evaluation it scores stable-baselines3's SAC with
(the same misses as ppt's own evaluation, on the same unseen planes and targets), and, where
stable-baselines3 is installed (``pip install -e '.[baselines]'``), a tiny run of both learners."""

import functools
import importlib
import json
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from ppt.config import configure
from ppt.host import sample_plane_sets
from ppt.learn import relabel, sac, updates
from ppt.learn.evaluation import evaluate
from ppt.sim.model import build_fleet

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
baselines = importlib.import_module("baselines")

TINY = ["--preset", "tiny", "--search", "none"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["history=5"], "history=5"),
        (["identity=privileged"], "identity=privileged"),
        (["critic=miss"], "leave critic=reward"),
        (["setting=multistep"], "one-step"),
        (["--budget-seconds", "0"], "must be > 0"),
        (["--max-throws", "0"], "--max-throws"),
        (["--torch-threads", "0"], "--torch-threads"),
        (["sac.learning_rat=1"], "unknown config key"),
        (["--learners", "brax"], "more throws (8) than learning_starts (8)"),  # tiny: 8 throws, learning at 8
        (["--brax-evals", "1"], "--brax-evals"),
    ],
)
def test_refuses_what_the_learners_cannot_share_before_compiling(args, message, capsys):
    started = time.perf_counter()
    assert baselines.main([*TINY, *args]) == 2
    assert message in capsys.readouterr().err
    assert time.perf_counter() - started < 5  # refused before any plane is built or program compiled


def test_reached_is_the_first_point_at_or_below_the_threshold():
    curve = [{"seconds": s, "throws": t, "miss_mean": m} for s, t, m in [(1, 0, 3.0), (5, 64, 0.5), (9, 128, 0.4)]]
    assert baselines.reached(curve, 0.5) == {"seconds": 5, "throws": 64}
    assert baselines.reached(curve, 0.45) == {"seconds": 9, "throws": 128}
    assert baselines.reached(curve, 0.3) is None


def test_brax_trains_with_ppts_sizes():
    config = configure("cpu", "onestep", ["history=0"])
    got = baselines.brax_settings(config, evals=7)
    per_step = (config.envs, config.gradient_steps, config.sac.batch_size)  # per step, as ppt's
    assert (got["num_envs"], got["grad_updates_per_step"], got["batch_size"]) == per_step == (64, 32, 256)
    assert (got["num_timesteps"], got["episode_length"], got["min_replay_size"]) == (config.throws, 1, 100)
    assert got["max_replay_size"] == config.throws and got["hidden_layer_sizes"] == (256, 256)
    assert (got["learning_rate"], got["discounting"], got["tau"]) == (1e-3, 0.99, 0.005)  # the cpu preset's
    assert got["num_eval_envs"] == config.eval_episodes and got["deterministic_eval"] and got["num_evals"] == 7


def test_stopwatch_leaves_out_paused_time():
    clock = baselines.Stopwatch()
    with clock.paused():
        time.sleep(0.2)
    assert clock.elapsed() < 0.1


def test_ppt_gradient_steps_count_from_learning_starts():
    config = configure("cpu", "onestep", ["history=0"])  # 64 planes a step, 32 gradient steps, learning starts 100
    assert [baselines.ppt_updates(config, s) for s in (0, 1, 2, 3)] == [0, 0, 32, 64]


def test_evaluation_scores_actions_as_ppt_evaluates_its_agent():
    # The scorer that SB3's policy is evaluated with gives ppt's agent the misses of ppt's own evaluation.
    config = configure("tiny", "onestep", ["history=0"])
    unseen = build_fleet(sample_plane_sets(config)[1])
    evaluation = baselines.Evaluation(config, unseen)
    assert evaluation.episodes == config.eval_episodes and evaluation.observations.shape == (config.eval_episodes, 6)
    agent = jax.jit(sac.init, static_argnums=(1, 2, 3))(jax.random.PRNGKey(0), 6, relabel.ACTION_DIM, config.sac)
    # With n = 0 an evaluation reads only the agent of a train state (no VAE, no replay): the rest stays empty.
    state = updates.TrainState(
        sac=agent, **dict.fromkeys(("vae", "replay", "plane_store", "envs", "rng", "step", "vae_updates"))
    )
    own = -np.asarray(jax.jit(functools.partial(evaluate, config=config))(state, unseen, evaluation.rng))[:, -1]
    actions = np.asarray(sac.act(agent, evaluation.observations, None, config.sac))
    np.testing.assert_allclose(evaluation.misses(actions), own, rtol=1e-5)
    assert not np.allclose(evaluation.misses(-actions), own)  # the actions matter
    with pytest.raises(ValueError, match="shape"):
        evaluation.misses(actions[:1])


@pytest.mark.smoke  # SB3, torch and ppt's tiny programs, compiled cold: about 30 s (make smoke)
def test_both_learners_on_a_tiny_setting(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "baselines.json"
    args = [*TINY, "--budget-seconds", "300", "--max-throws", "16", "--eval-every-seconds", "0.5", "--json", str(out)]
    assert baselines.main(args) == 0
    result = json.loads(out.read_text())
    assert result["versions"]["stable-baselines3"] and result["evaluation"]["episodes"] == 4
    assert set(result["learners"]) == {"ppt", "sb3"} and set(result["thresholds"]) == {
        *baselines.PAPER_MISS,
        "ppt_final",
    }
    for name, run in result["learners"].items():
        curve = run["curve"]
        assert curve[0]["throws"] == 0 and curve[-1]["throws"] == run["throws"], name
        assert np.all(np.diff([p["seconds"] for p in curve]) > 0) and np.all(np.diff([p["throws"] for p in curve]) >= 0)
        assert all(math.isfinite(p["miss_mean"]) and p["miss_mean"] >= 0 for p in curve), name
    ppt, sb3 = result["learners"]["ppt"], result["learners"]["sb3"]
    assert ppt["throws"] == 8 and ppt["finished_run"]  # tiny: 2 steps of 4 planes, the whole run
    assert sb3["throws"] == 16 and sb3["curve"][-1]["gradient_steps"] > 0  # stopped by --max-throws, after learning
    assert sb3["settings"]["learning_rate"] == 3e-4 and sb3["settings"]["ent_coef"] == "auto"  # SB3's defaults
    assert sb3["settings"]["torch_threads"] == 1
    assert result["thresholds"]["ppt_final"] == ppt["curve"][-1]["miss_mean"]
    first = baselines.reached(ppt["curve"], ppt["curve"][-1]["miss_mean"])
    assert ppt["reached"]["ppt_final"] == first


@pytest.mark.smoke  # Brax's SAC and ppt's tiny programs, compiled cold: about a minute (make smoke)
def test_brax_on_a_tiny_setting(tmp_path):
    out = tmp_path / "baselines.json"
    args = [*TINY, "episodes=64", "--learners", "brax", "--brax-evals", "3", "--json", str(out)]
    assert baselines.main(args) == 0
    run = json.loads(out.read_text())["learners"]["brax"]
    assert [p["throws"] for p in run["curve"]][0] == 0 and run["curve"][-1]["throws"] == run["throws"] == 64
    assert all(math.isfinite(p["miss_mean"]) and p["miss_mean"] >= 0 for p in run["curve"])
    assert math.isfinite(run["final_exact"]["miss_mean"]) and run["settings"]["num_envs"] == 4
