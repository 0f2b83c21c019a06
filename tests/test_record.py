"""experiments/record.py, the one JSON shape of results.py and tuning.py: what it holds from made-up
misses, that both programs write it alike for the same agents, and that the shapes they wrote
before it, committed under docs/, read into it with their numbers kept."""

import importlib
import json
import sys
import types
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))  # as when run as a script: results.py imports record

record = importlib.import_module("record")
results = importlib.import_module("results")
tuning = importlib.import_module("tuning")


def test_a_record_pools_seeds_and_episodes_per_throw_with_the_best_launch_and_the_training_planes_beside():
    miss = np.array([[[0.3, 0.05], [0.5, 0.15]], [[0.1, 0.05], [0.3, 0.25]]])  # (seeds 2, episodes 2, throws 2)
    best = np.array([[0.1, 0.02], [0.2, 0.5]])
    sets = {7: record.SetScores(record.Scored(miss, miss / 10), {"refined": record.Scored(miss / 2)}, best)}
    train = record.Scored(np.full((2, 3, 2), 0.4))
    got = record.record([4, 5], sets, train, changes={"refined": {"refine_steps": 3}}, search="cheap", config={},
                        versions={}, device={}, train_seconds=1.0, seconds=2.0)  # fmt: skip
    (s,) = got["sets"]
    assert s["eval_seed"] == 7 and got["seeds"] == [4, 5] and got["search"] == "cheap"
    np.testing.assert_allclose(s["agent_mean_miss"], [0.3, 0.125])
    np.testing.assert_allclose(s["agent_seed_means"], [[0.4, 0.1], [0.2, 0.15]])
    np.testing.assert_allclose(s["agent_within_0.1"], [0.25, 0.5])  # 0.1 m counts as within
    np.testing.assert_allclose(s["estimate_error"], [0.03, 0.0125])
    np.testing.assert_allclose(s["best_launch_mean_miss"], [0.15, 0.26])
    np.testing.assert_allclose(s["best_launch_within_0.1"], [0.5, 0.5])
    np.testing.assert_allclose(s["agent_mean_miss_reachable"], [0.2, 0.05])
    (refined,) = got["evaluations"]["refined"]["sets"]
    assert got["evaluations"]["refined"]["changes"] == {"refine_steps": 3} and "estimate_error" not in refined
    np.testing.assert_allclose(refined["agent_mean_miss"], [0.15, 0.0625])
    assert refined["best_launch_mean_miss"] == s["best_launch_mean_miss"]  # the same planes and targets
    np.testing.assert_allclose(got["train"]["agent_seed_means"], [[0.4, 0.4], [0.4, 0.4]])
    assert "best_launch_mean_miss" not in got["train"]
    assert record.headline(got) == got["evaluations"]["refined"]["sets"]
    np.testing.assert_allclose(record.seed_means(got["sets"]), [0.1, 0.15])  # the last throw, per seed


def test_the_reach_split_averages_the_agent_and_the_best_launch_over_the_targets_a_launch_comes_close_to():
    best = np.array([[0.02, 0.5], [0.1, 0.3], [0.4, 0.05]])  # (E=3, T=2); 0.1 m counts as within
    miss = np.stack([best + 0.1, best + 0.3])  # two seeds
    split = record.reach_split(miss, best, reach=0.1)
    np.testing.assert_allclose(split["reachable_share"], [2 / 3, 1 / 3])
    np.testing.assert_allclose(split["best_launch_mean_miss_reachable"], [0.06, 0.05])
    np.testing.assert_allclose(split["agent_mean_miss_reachable"], [0.06 + 0.2, 0.05 + 0.2])  # pooled over seeds
    np.testing.assert_allclose(split["agent_mean_miss_unreachable"], [0.6, 0.6])
    np.testing.assert_allclose(split["best_launch_mean_miss_unreachable"], [0.4, 0.4])
    assert record.reach_split(miss, best, reach=0.0)["agent_mean_miss_reachable"] == [None, None]  # no episode


def test_results_and_tuning_write_the_same_record_for_the_same_agents(tmp_path, monkeypatch):
    """Both programs with their training and evaluation replaced by the same made-up misses: the
    run's record of results.py and the variant's of tuning.py hold the same keys and values."""
    rng = np.random.default_rng(0)
    unseen = {e: rng.uniform(0, 1, (2, 4, 6)) for e in (1, 2)}  # (seeds, episodes, throws)
    train = rng.uniform(0, 1, (2, 4, 6))
    mesh = types.SimpleNamespace(devices=np.array(jax.devices()[:1]))

    def sweep(config, seeds, out, *args, **kwargs):
        return importlib.import_module("sweep").Swept(None, {"train": -train, "unseen": None}, 1.5, mesh, (None, None))

    def one_set(config, states, evaluations, search=None, cache=None):
        miss = unseen[config.evaluation.seed]
        return record.SetScores(record.Scored(miss), {n: record.Scored(miss / 2) for n in evaluations})

    for program in (results, tuning):
        monkeypatch.setattr(program, "run_sweep", sweep)
        monkeypatch.setattr(program, "evaluate_set", one_set)
    common = ["--preset", "tiny", "--setting", "onestep", "critic=miss", "--seeds", "0", "1", "--eval-seeds", "1", "2",
              "--refine-steps", "2", "--out", str(tmp_path / "runs")]  # fmt: skip
    assert results.main([*common, "--name", "n5", "--search", "none", "--json", str(tmp_path / "r.json")]) == 0
    assert tuning.main([*common, "--variants", "base", "--json", str(tmp_path / "t.json")]) == 0
    run = json.loads((tmp_path / "r.json").read_text())
    variant = json.loads((tmp_path / "t.json").read_text())["variants"]["base"]
    assert set(run) - {"name"} == set(variant) - {"overrides"}
    for key in ("seeds", "search", "sets", "evaluations", "train", "config", "versions", "device"):
        assert run[key] == variant[key], key
    assert [s["eval_seed"] for s in run["sets"]] == [1, 2] and list(run["evaluations"]) == ["refined"]
    np.testing.assert_allclose(run["train"]["agent_mean_miss"], train.mean(axis=(0, 1)))
    np.testing.assert_allclose(run["evaluations"]["refined"]["sets"][1]["agent_seed_means"], unseen[2].mean(1) / 2)
    assert run["device"]["platform"] == "cpu" and len(run["device"]["devices"]) == 1


def test_a_results_json_written_before_the_record_reads_into_it_and_joins_as_it_did():
    """The GPU bank agent's two runs (docs/notebook/08): their sets scored the fitted launches, the
    policy's own in ``mode_sets``; read into the record and joined, they give the joined file the
    notebook committed, read the same way."""
    folder = ROOT / "docs" / "results" / "gpu_h200_bank"
    old = json.loads((folder / "onestep_n5_bank_fitted.json").read_text())
    new = record.upgrade(old)
    assert new["sets"] == old["mode_sets"] and new["evaluations"]["fitted"]["sets"] == old["sets"]
    assert new["evaluations"]["fitted"]["changes"] == old["evaluation"] and record.headline(new) == old["sets"]
    assert new["device"] == {"devices": old["devices"]} and new["train"] is None
    assert new["config"]["evaluation"]["seed"] == old["config"]["eval_seed"] and "eval_seed" not in new["config"]
    assert record.upgrade(new) == new  # a record reads as it is
    runs = [record.load(folder / f) for f in ("onestep_n5_bank_fitted.json", "onestep_n5_bank_fitted_sets31.json")]
    assert results.join_results(runs) == record.load(folder / "onestep_n5_bank_fitted_joined.json")


def test_a_tuning_variant_written_before_the_record_reads_into_it_its_unkept_throws_none():
    old = {
        "overrides": ["designs=1000"], "per_throw_unseen": [[0.9, 0.3], [0.8, 0.2]], "unseen_mean_miss": [0.3, 0.2],
        "unseen_seed_means": [[0.25, 0.35], [0.1, 0.3]], "unseen_within_0.1": [0.4, 0.5], "train_mean_miss": 0.1,
        "train_seed_means": [0.05, 0.15], "estimate_error_unseen": [[0.3, 0.2], [0.3, 0.1]],
        "estimate_error_train": [0.3, 0.05], "train_seconds": 10.0, "seconds": 12.0, "config": {"setting": "onestep"},
        "refined": {"refine_steps": 10, "per_throw_unseen": [[0.9, 0.2], [0.8, 0.1]], "unseen_mean_miss": [0.2, 0.1],
                    "unseen_seed_means": [[0.15, 0.25], [0.05, 0.15]]},
    }  # fmt: skip
    file = {"seeds": [0, 1], "eval_seeds": [4, 5], "versions": {"commit": "abc"}, "variants": {"v": old}}
    new = record.upgrade(file)["variants"]["v"]
    assert [s["eval_seed"] for s in new["sets"]] == [4, 5] and new["seeds"] == [0, 1] and new["search"] == "none"
    assert new["sets"][1] == {"eval_seed": 5, "agent_mean_miss": [0.8, 0.2], "agent_seed_means": [[None, 0.1], [None, 0.3]],
                              "agent_within_0.1": [None, 0.5], "estimate_error": [0.3, 0.1]}  # fmt: skip
    assert new["train"] == {"agent_mean_miss": [None, 0.1], "agent_seed_means": [[None, 0.05], [None, 0.15]],
                            "estimate_error": [0.3, 0.05]}  # fmt: skip
    refined = new["evaluations"]["refined"]
    assert refined["changes"] == {"refine_steps": 10} and refined["sets"][0]["agent_mean_miss"] == [0.9, 0.2]
    assert new["versions"] == {"commit": "abc"} and new["overrides"] == ["designs=1000"]
    np.testing.assert_allclose(record.seed_means(new["sets"]), [0.175, 0.325])


@pytest.mark.parametrize("name", ["identity_fresh.json", "identity_fresh_summary_none.json"])
def test_an_ablations_json_written_before_the_record_gives_the_table_it_gave(name, capsys):
    """docs/results/cpu_identity_fresh/ (docs/notebook/04): ``compare`` on the variants read into the
    record gives the summary the run stored beside them, and ``--table`` prints it."""
    path = ROOT / "docs" / "results" / "cpu_identity_fresh" / name
    old = json.loads(path.read_text())
    new = record.load(path)
    got = tuning.compare(new["variants"], old["reference"])
    assert set(got) == set(old["summary"])
    for variant, summary in old["summary"].items():
        for key, value in summary.items():
            assert got[variant][key] == pytest.approx(value, nan_ok=True), (variant, key)
    assert importlib.import_module("ablations").main(["--table", str(path)]) == 0
    table = capsys.readouterr().out
    for variant, summary in old["summary"].items():
        assert f"| identity | {old['setting']} | {variant} | {summary['unseen_mean_miss'][0]:.3f} |" in table
