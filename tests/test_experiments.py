"""Every script in experiments/ on its smallest setting, in this process (one JAX start-up, one
compilation cache): each writes its artefact, and the artefact holds finite numbers under the
expected keys. What the numbers mean is tested in the library's own tests; these catch a script
that no longer runs or writes something else."""

import json
import sys

import numpy as np
import pytest

from tests.scripts import finite, read_json, script

TINY = ["--preset", "tiny", "episodes=8"]  # multistep: 8 episodes of 6 throws, 4 planes a step


@pytest.mark.xdist_group("tiny_sweep")
def test_sweep(tiny_sweep):
    # conftest's in-process sweep: 4 seeds on 1 device (tests/test_sweep.py shards the same over 4).
    sweep_dir = tiny_sweep
    result = read_json(sweep_dir / "aggregate.json")
    assert result["seeds"] == [0, 1, 2, 3] and len(result["devices"]) == 1
    assert sorted(result["per_throw"], key=int) == [str(t) for t in range(1, 7)]
    for row in result["per_throw"].values():
        assert len(row["seed_means"]) == 4 and finite(row["seed_means"], row["pooled_mean"], row["pooled_std"])
        assert row["mean_over_seeds"] <= 0  # rewards are negative misses
    assert "paper" in (sweep_dir / "aggregate.md").read_text()
    assert (sweep_dir / "checkpoint").is_dir() and read_json(sweep_dir / "config.json")["setting"] == "multistep"
    for seed in range(4):
        folder = sweep_dir / f"seed_{seed}"
        assert set(read_json(folder / "evaluation.json")) == {"train", "unseen"}
        assert len((folder / "metrics.csv").read_text().splitlines()) == 1 + 12  # header, 12 steps
        assert (folder / "figures" / "learning_curve.png").stat().st_size > 0


@pytest.mark.xdist_group("tiny_sweep")
def test_paper_figures(tiny_sweep, tmp_path):
    sweep_dir = tiny_sweep
    # One multistep sweep stands in for all three: the script only reads their CSVs.
    args = ["--onestep0", sweep_dir, "--onestep5", sweep_dir, "--multistep", sweep_dir, "--out", tmp_path]
    assert script("paper_figures").main([str(a) for a in args]) == 0
    for name in ("fig3a_onestep.png", "fig3b_multistep.png"):
        assert (tmp_path / name).stat().st_size > 0, name


@pytest.mark.smoke  # the sweep's training comes cached, but its evaluation and two searches compile: minutes
def test_results(tmp_path):
    out, summary = tmp_path / "results.json", tmp_path / "summary.json"
    # The sweep's seeds and config: its training program comes from the compilation cache.
    args = [*TINY, "--name", "smoke", "--seeds", "0", "1", "2", "3", "--eval-seeds", "1", "2", "--search", "cheap",
            "--out", str(tmp_path / "sweep"), "--json", str(out), "--summary", str(summary),
            "--best-launch-cache", str(tmp_path / "best")]  # fmt: skip
    assert script("results").main(args) == 0
    assert len(list((tmp_path / "best").glob("*.npy"))) == 2  # one search per set, kept for the next run
    result = read_json(out)
    assert result["seeds"] == [0, 1, 2, 3] and [s["eval_seed"] for s in result["sets"]] == [1, 2]
    for s in result["sets"]:
        assert len(s["agent_mean_miss"]) == 6 and np.shape(s["agent_seed_means"]) == (4, 6)
        assert finite(s["agent_mean_miss"], s["best_launch_mean_miss"], s["best_launch_within_0.1"])
        assert min(s["agent_mean_miss"]) >= 0 and min(s["best_launch_mean_miss"]) >= 0
        assert len(s["reachable_share"]) == len(s["agent_mean_miss_reachable"]) == 6
        assert all(0 <= share <= 1 for share in s["agent_within_0.1"])
    assert np.shape(read_json(summary)["smoke"]["best_launch_mean_miss"]) == (2, 6)  # multistep: a list per throw
    assert result["evaluations"] == {} and result["device"]["platform"] == "cpu"
    # the training planes: the sweep's last periodic evaluation of them, as its eval.csv logged it
    rows = np.genfromtxt(tmp_path / "sweep" / "seed_0" / "eval.csv", delimiter=",", names=True)
    last = rows[(rows["split"] == 0) & (rows["step"] == rows["step"].max())]
    np.testing.assert_allclose(result["train"]["agent_seed_means"][0], -last["mean"], rtol=1e-5)


@pytest.mark.smoke  # a tiny run, its evaluation and a search compiled cold: half a minute (make smoke)
def test_miss_anatomy(tmp_path):
    out = tmp_path / "anatomy.json"
    args = [*TINY, "--setting", "onestep", "history=2", "--eval-seeds", "1", "--search", "cheap",
            "--out", str(tmp_path / "run"), "--json", str(out)]  # fmt: skip
    assert script("miss_anatomy").main(args) == 0
    result = read_json(out)
    assert result["episodes"] == sum(b["episodes"] for b in result["by_radius"]) > 0
    assert finite(result["agent_mean_miss"], result["best_launch_mean_miss"], result["per_set"][0]["agent_mean_miss"])


def test_miss_anatomy_refuses_what_it_cannot_read(tmp_path):
    out = tmp_path / "anatomy.json"
    assert script("miss_anatomy").main([*TINY, "--setting", "multistep", "--json", str(out)]) == 2
    assert script("miss_anatomy").main([*TINY, "--setting", "onestep", "--fit-steps", "3", "--json", str(out)]) == 2
    assert not out.exists()


def test_the_anatomy_splits_the_excess_by_distance_and_tail_and_reads_launches_from_flights():
    from ppt.sim.throw import launch_from_action

    anatomy = script("miss_anatomy")
    action = np.array([[30.0, 10.0, 8.0], [-12.0, -40.0, 4.5]], np.float32)  # pitch, yaw (deg), speed (m/s)
    velocity = np.asarray(launch_from_action(action, np.zeros((2, 3), np.float32)).velocity)
    trajectory = np.zeros((2, 4, 10))
    trajectory[:, 0, 3:6] = velocity
    np.testing.assert_allclose(anatomy.launch_pitch_speed(trajectory), action[:, ::2], rtol=1e-5)
    # four episodes: two near targets hit as well as the best launch, two far ones missed by 0.4 and 0.2 m
    agent, best = np.array([0.05, 0.05, 0.45, 0.25]), np.array([0.05, 0.05, 0.05, 0.05])
    radius = np.array([4.0, 6.0, 9.5, 8.0])
    launches = np.array([[10.0, 5.0], [10.0, 5.0], [0.0, 6.0], [2.0, 7.0]])
    a = anatomy.anatomy(agent, best, radius, launches, launches + [20.0, 3.0])
    assert [b["episodes"] for b in a["by_radius"]] == [1, 1, 1, 1]
    assert [b["share_of_excess"] for b in a["by_radius"]] == pytest.approx([0, 0, 1 / 3, 2 / 3])
    assert a["excess_share_of_worst"]["0.5"] == pytest.approx(1.0) and a["excess_share_of_worst"]["0.1"] == 0.0
    missed = a["reachable_missed"]
    assert missed["share"] == 0.5 and missed["share_of_excess"] == pytest.approx(1.0)
    assert missed["agent_median_pitch_speed"] == pytest.approx([1.0, 6.5])
    assert missed["best_launch_median_pitch_speed"] == pytest.approx([21.0, 9.5])


def test_runs_of_one_command_on_other_sets_join_into_one_summary_and_must_agree_where_they_overlap(
    tmp_path, fake_record
):
    results = script("results")
    refined = {"refined": {"refine_steps": 10}}

    def run(eval_seeds, **changes):
        return fake_record(eval_seeds, changes=refined, **changes)

    def join(*runs):
        paths = []
        for i, r in enumerate(runs):
            paths.append(tmp_path / f"run{i}.json")
            paths[-1].write_text(json.dumps(r))
        args = ["--name", "n5", "--from-json", *map(str, paths), "--summary", str(tmp_path / "s.json")]
        return results.main([*args, "--json", str(tmp_path / "joined.json")])

    assert join(run([1, 2]), run([3, 1])) == 0  # the second run redid set 1: the same agents
    got = read_json(tmp_path / "s.json")["n5"]
    assert got["eval_seeds"] == [1, 2, 3] and got["agent_mean_miss"] == [0.5, 1.0, 1.5]  # the refined launches
    assert got["best_launch_mean_miss"] == [0.1, 0.2, 0.3] and got["evaluation"] == {"refine_steps": 10}
    joined = read_json(tmp_path / "joined.json")
    assert [r["eval_seeds"] for r in joined["joined_runs"]] == [[1, 2], [3, 1]]
    assert (
        [s["eval_seed"] for s in joined["sets"]]
        == [1, 2, 3]
        == [s["eval_seed"] for s in joined["evaluations"]["refined"]["sets"]]
    )
    assert join(run([1, 2]), run([3, 1], shift=0.01)) == 2  # set 1 differs: other agents
    with pytest.raises(SystemExit):  # several runs and no --json: the summary would name no one file
        results.main(["--name", "n5", "--from-json", *map(str, tmp_path.glob("run*.json")), "--summary", "s.json"])
    assert join(run([1, 2]), fake_record([3])) == 2  # another evaluation (none)
    assert join(run([1, 2]), run([3], seeds=[0])) == 2  # other training seeds
    assert join(run([1, 2]), run([3], versions={"commit": "def"})) == 2  # another commit
    assert join(run([1, 2]), run([3], device={"platform": "cpu", "kind": "cpu", "devices": ["cpu:0"]})) == 2
    assert join(run([1, 2]), run([3], train=0.6)) == 2  # the training planes scored otherwise: other agents
    best_differs = run([3, 1])
    best_differs["evaluations"]["refined"]["sets"][1]["best_launch_mean_miss"][-1] = 0.2
    assert join(run([1, 2]), best_differs) == 2  # the same agents' misses, another search's
    assert read_json(tmp_path / "joined.json")["joined_runs"][1]["eval_seeds"] == [3, 1]  # refusals wrote nothing


def test_results_refuses_a_fit_without_refinement_before_training(tmp_path):
    out = tmp_path / "results.json"
    args = [*TINY, "--name", "x", "--setting", "onestep", "--fit-steps", "3", "--json", str(out)]
    assert script("results").main(args) == 2
    assert script("results").main([*args[:-4], "--refine-steps", "2", "--json", str(out)]) == 2  # critic=value
    assert not out.exists()


def test_a_results_json_merges_into_the_summary_later_last_throw_for_onestep(tmp_path, fake_record):
    results = script("results")
    config = {"setting": "onestep", "history": 1, "designs": 10, "design_filter": 0.0, "gradient_steps": 4}
    (tmp_path / "one.json").write_text(json.dumps(fake_record([1, 2], throws=2, config=config)))
    fitted = {"refine_steps": 10, "fit_steps": 3}
    multi = fake_record([1, 2], throws=2, config={**config, "setting": "multistep"}, changes={"fitted": fitted})
    (tmp_path / "multi.json").write_text(json.dumps(multi))
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps({"kept": {"eval_seeds": [9]}}))
    for name, source in (("one", "one.json"), ("multi", "multi.json")):
        assert results.main(["--name", name, "--from-json", str(tmp_path / source), "--summary", str(summary)]) == 0
    got = read_json(summary)
    assert got["kept"] == {"eval_seeds": [9]}
    assert got["one"]["agent_mean_miss"] == [1.0, 2.0] and got["one"]["best_launch_mean_miss"] == [0.1, 0.2]
    assert got["multi"]["agent_mean_miss"] == [[0.5, 0.5], [1.0, 1.0]]  # every throw, of the fitted launches
    assert got["multi"]["evaluation"] == fitted and got["one"]["evaluation"] == {}  # which launches were scored
    assert (
        got["one"]["eval_seeds"] == [1, 2] and got["one"]["commit"] == "abc" and got["one"]["config"]["relabel"] is None
    )
    assert got["one"]["devices"] == ["cuda:0"] and got["one"]["training_seeds"] == [0, 1, 2]
    (tmp_path / "bad.json").write_text("{")
    assert results.main(["--name", "x", "--from-json", str(tmp_path / "bad.json"), "--summary", str(summary)]) == 2
    (tmp_path / "unsearched.json").write_text(json.dumps(fake_record([1], config=config, search="none")))
    assert (
        results.main(["--name", "x", "--from-json", str(tmp_path / "unsearched.json"), "--summary", str(summary)]) == 2
    )
    assert "x" not in read_json(summary)


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_oracle_eval(tmp_path):
    out = tmp_path / "oracle.json"
    assert script("oracle_eval").main(["--preset", "tiny", "--search", "cheap", "--json", str(out)]) == 0
    result = read_json(out)
    assert result["setting"] == "onestep" and result["search"] == "cheap" and result["episodes"] == 4
    best, grid = result["mean_best_launch_miss"], result["mean_grid_miss"]
    assert len(best) == result["throws"] == 6  # one-step, n = 5: the evaluation's six throws per plane
    assert finite(best, grid, result["mean_cem_miss"]) and np.all(np.asarray(best) <= np.asarray(grid))
    assert 0 <= result["fraction_within_0.10m"] <= 1


def test_arm_reach(tmp_path):
    out, figure = tmp_path / "reach.json", tmp_path / "reach.png"
    args = ["--samples", "300", "--bin", "25", "--json", str(out), "--figure", str(figure)]
    assert script("arm_reach").main(args) == 0
    result = read_json(out)
    bins = result["bins"]
    assert [b["pitch"][0] for b in bins] == [-20.0, 5.0, 30.0] and bins[-1]["pitch"][1] == 45.0  # the task's pitch
    assert all(b["speed"] >= b["sampled_speed"] >= 0 and 0 <= b["speed_share"] <= 1 for b in bins)
    assert np.isclose(result["reachable_share"], np.mean([b["speed_share"] for b in bins]))
    assert 0 < result["fastest_level"] <= result["fastest"] < 12 and figure.stat().st_size > 0


@pytest.mark.smoke  # a tiny run and its evaluation compiled cold, the release solve (make smoke)
def test_arm_agent_flies_the_runs_launches_from_the_arm(tmp_path):
    """A tiny run at the arm's speeds: per throw, the hand's misses are the run's own evaluation's, the
    arm's are finite, and the arm gives most launches within its tolerance."""
    from ppt import train

    run, out = tmp_path / "run", tmp_path / "agent.json"
    quiet = ["--no-progress", "--no-clip", "--no-best-launch"]
    assert (
        train.main(["--preset", "tiny", *quiet, "episodes=4", "--run-dir", str(run), "task.bounds.speed=(3.0, 3.2)"])
        == 0
    )
    assert script("arm_agent").main([str(run), "--eval-seeds", "1", "--json", str(out)]) == 0
    result = read_json(out)
    (one,) = result["sets"]
    assert len(one["mean_miss"]["hand"]) == len(one["mean_miss"]["arm"]) == 6 and finite(one["mean_miss"]["arm"])
    speed, yaw = one["asked"]["speed"], one["asked"]["yaw_from_target"]
    assert 3.0 - 1e-4 <= speed["min"] <= speed["max"] <= 3.2 + 1e-4 and -45.01 <= yaw["min"] <= yaw["max"] <= 45.01
    assert one["within_share"] > 0.5 and len(one["per_launch"]["within"]) == 6 * len(one["per_launch"]["asked"]) // 6


def test_arm_inverse(tmp_path):
    """A few launches: the reachable ones are flown, corrected, and scored; the box share follows from
    the drawn share and the drawn speeds' part of the task's speeds."""
    out, figure = tmp_path / "inverse.json", tmp_path / "inverse.png"
    args = ["--launches", "6", "--starts", "4", "--iterations", "40", "--rounds", "0", "2", "--json", str(out)]
    assert script("arm_inverse").main([*args, "--figure", str(figure)]) == 0
    result = read_json(out)
    assert result["engine"] == "c" and len(result["reachable"]) == 6 and figure.stat().st_size > 0
    reached = sum(result["reachable"])
    assert np.isclose(result["reachable_box_share"], reached / 6 * (3.6 - 3.0) / (12.0 - 3.0))
    for rounds in ("0", "2"):
        assert len(result["rounds"][rounds]["within"]) == reached
    with pytest.raises(SystemExit):
        script("arm_inverse").main(["--top-speed", "20"])


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_range_search(tmp_path):
    args = ["--cpu", "--designs", "2", "--targets", "2", "--batch", "2", "--search", "cheap", "--out", str(tmp_path)]
    assert script("range_search").main(args) == 0
    result = read_json(tmp_path / "range_search.json")
    assert result["designs"] == 2 and len(result["per_design"]["median_best_launch_miss"]) == 2
    assert finite(result["median_best_launch_miss_all"], result["per_design"]["median_best_launch_miss"])
    assert 0 <= result["fraction_usable"] <= 1 and len(result["winglet_bins"]) == 10
    assert (tmp_path / "range_search.png").stat().st_size > 0


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_sensitivity(tmp_path):
    assert script("sensitivity").main(["--levels", "2", "--out", str(tmp_path)]) == 0
    result = read_json(tmp_path / "sensitivity.json")
    assert result["levels"] == 2 and len(result["parameters"]) == 8
    assert all(finite(p["max_ssd"], p["range_mm"]) and p["max_ssd"] >= 0 for p in result["parameters"].values())
    assert (tmp_path / "sensitivity.png").stat().st_size > 0


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_plot_throws(tmp_path, capsys):
    assert script("plot_throws").main(["--designs", "2", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "throws.png").stat().st_size > 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("reference throw"))
    lift, drag = (float(w) for w in line.replace(",", " ").split() if w.replace(".", "", 1).isdigit())
    assert 0 < drag < lift  # lift carries the base dart further than drag alone


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_glide_polar(tmp_path):
    out = tmp_path / "polar.json"
    args = ["--designs", "0", "--grid", "1", "1", "1", "--glide-time", "2", "--window", "1", "--json", str(out),
            "--out", str(tmp_path)]  # fmt: skip
    assert script("glide_polar").main(args) == 0
    result = read_json(out)
    keys = ("steady_glide_ratio", "trim_angle_deg", "ld_at_trim", "ld_max", "ld_max_alpha_deg")
    assert finite(*(result[k] for k in keys), *result["ranges_from_3m"].values())
    assert set(result["upright_fraction"]) == {"base"} and 0 <= result["upright_fraction"]["base"] <= 1
    assert (tmp_path / "glide_polar.png").stat().st_size > 0


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_pretrain_vae(tmp_path, monkeypatch):
    out = tmp_path / "vae"
    argv = ["--train-designs", "2", "--throws", "2", "--probe-designs", "2", "--probe-throws", "4", "--epochs", "1",
            "--batch", "4", "--out", str(out)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["pretrain_vae.py", *argv])  # its main() reads sys.argv
    script("pretrain_vae").main()
    report = read_json(out / "metrics.json")["beta_1"]
    heldout, probes = report["heldout"], report["probes"]
    assert finite(heldout["nll_per_trajectory"], heldout["kl_per_trajectory"], *heldout["mse"].values())
    assert 0 <= probes["latent"]["knn_design_accuracy"] <= 1 and probes["chance_accuracy"] == 0.5
    assert len(report["history"]) == 1 and finite(report["history"][0]["loss"])
    assert (out / "vae").is_dir() and (out / "reconstructions.png").stat().st_size > 0


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_bench_sim(tmp_path, monkeypatch):
    out = tmp_path / "bench.json"
    argv = ["--batches", "2", "--steps", "20", "--distinct", "2", "--repeats", "1", "--json", str(out)]
    monkeypatch.setattr(sys, "argv", ["bench_sim.py", *argv])  # its main() reads sys.argv
    script("bench_sim").main()
    (row,) = read_json(out)["rows"]
    assert row["batch"] == 2 and row["steps"] >= 20 and row["mujoco_c"]["steps"] == 20  # ppt's: whole records
    assert finite(row["plane_steps_per_s"], row["ratio_vs_mujoco_c"], row["mujoco_c"]["plane_steps_per_s"])
    assert row["plane_steps_per_s"] > 0


@pytest.mark.smoke  # two tiny runs of the main job in child processes, the first compiled cold (make smoke)
def test_bench_main_runs_the_main_job_cold_then_warm_on_one_cache(tmp_path):
    out, cache = tmp_path / "main.json", tmp_path / "cache"
    train = ["--preset", "tiny", "episodes=8", "--no-clip", "--no-best-launch"]
    assert (
        script("bench_main").main(["--json", str(out), "--cache", str(cache), "--out", str(tmp_path), "--", *train])
        == 0
    )
    cold, warm = read_json(out)["runs"]
    assert (cold["cache"], warm["cache"]) == ("cold", "warm") and any(cache.iterdir())
    for run in (cold, warm):
        assert set(run["unseen_miss_per_throw"]) == {str(t) for t in range(1, 7)}
        assert finite(run["wall_s"], *run["timing"].values(), *run["unseen_miss_per_throw"].values())
    assert warm["unseen_miss_per_throw"] == cold["unseen_miss_per_throw"]  # the same seed: the same run
    assert warm["timing"]["compile"] < cold["timing"]["compile"]  # its programs came from the cache


@pytest.mark.smoke  # four tiny programs compiled cold (make smoke)
def test_bench_compile_times_each_program_of_the_main_job(tmp_path):
    out = tmp_path / "compile.json"
    assert script("bench_compile").main(["--preset", "tiny", "--json", str(out)]) == 0
    programs = read_json(out)["programs"]
    assert list(programs) == ["init", "chunk", "evaluate", "best_launch"]
    for figures in programs.values():
        assert figures["lower_s"] > 0 and figures["compile_s"] > 0 and figures["lowered_chars"] > 1000
    together = tmp_path / "together.json"
    assert script("bench_compile").main(["--preset", "tiny", "--together", "--json", str(together)]) == 0
    record = read_json(together)
    assert record["together"]["programs"] == ["init", "chunk", "evaluate"] and record["together"]["compile_s"] > 0
    assert [n for n, f in record["programs"].items() if "compile_s" in f] == ["best_launch"]


@pytest.mark.smoke  # MJX's arm step and a flight compile (make smoke)
def test_bench_arm_times_arm_throws(tmp_path):
    out = tmp_path / "arm.json"
    assert script("bench_arm").main(["--arms", "2", "--repeats", "1", "--json", str(out)]) == 0
    record = read_json(out)
    assert record["arms"] == 2 and record["min_s"] > 0 and record["first_call_s"] >= record["min_s"]
    assert record["release_speed_m_s"]["max"] > 0.1 and record["versions"]["jax"]


def test_bench_main_refuses_a_cache_that_is_not_empty(tmp_path, capsys):
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "entry").write_text("")
    argv = ["--json", str(tmp_path / "x.json"), "--cache", str(tmp_path / "cache")]
    assert script("bench_main").main(argv) == 2
    assert "not empty" in capsys.readouterr().err and not (tmp_path / "x.json").exists()


@pytest.mark.smoke  # three tiny training programs, compiled cold: minutes (make smoke)
def test_bench_train(tmp_path):
    out = tmp_path / "bench.json"
    assert script("bench_train").main(["--preset", "tiny", "--seeds", "2", "episodes=8", "--json", str(out)]) == 0
    result = read_json(out)
    assert result["steps_per_run"] == 12 and result["many_seeds"]["seeds"] == 2
    for part in ("fused_step", "one_seed", "many_seeds"):
        assert all(finite(v) and v >= 0 for k, v in result[part].items() if k != "seeds"), part


def test_tuning_compare_gives_t_intervals_and_paired_differences():
    tuning = script("tuning")

    def sets(*per_set):  # each set's last-throw mean and seed means; the first throw does not count
        return [{"agent_mean_miss": [9.0, np.mean(m)], "agent_seed_means": [[9.0, x] for x in m]} for m in per_set]

    variants = {  # two sets, three seeds: per seed the means over the sets are 1, 3, 2 and 2, 4, 3
        "ref": {"sets": sets([1.0, 3.0, 2.0], [1.0, 3.0, 2.0])},
        "other": {"sets": sets([1.0, 3.0, 2.0], [3.0, 5.0, 4.0])},
    }
    got = tuning.compare(variants, "ref")
    half = 4.302652729911275 / np.sqrt(3)  # t(0.975, 2) x sd 1 / sqrt(3)
    np.testing.assert_allclose(got["ref"]["interval_95"], [2 - half, 2 + half])
    np.testing.assert_allclose(got["other"]["seed_means"], [2.0, 4.0, 3.0])
    np.testing.assert_allclose(got["other"]["interval_95"], [3 - half, 3 + half])
    # Paired by seed: every seed is 1 m worse, so the difference's interval has no width.
    np.testing.assert_allclose(got["other"]["difference_to_reference"], 1.0)
    np.testing.assert_allclose(got["other"]["difference_interval_95"], [1.0, 1.0])
    assert got["ref"]["difference_to_reference"] == 0 and got["other"]["mean_over_sets"] == 3.0


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
@pytest.mark.xdist_group("tiny_sweep")
def test_ablations_reproduce_the_sweep_they_run(tiny_sweep, tmp_path, capsys):
    # One variant, conftest's sweep itself (identity=vae is the default): its programs come from the
    # compilation cache, and its seeds, trained again, must land where the sweep's did on evaluation.seed 1.
    out = tmp_path / "identity.json"
    args = ["identity", *TINY, "--variants", "vae", "--seeds", "0", "1", "2", "3", "--eval-seeds", "1",
            "--out", str(tmp_path / "runs"), "--json", str(out)]  # fmt: skip
    assert script("ablations").main(args) == 0
    result = read_json(out)
    variant = result["variants"]["vae"]
    swept = [-read_json(tiny_sweep / f"seed_{s}" / "evaluation.json")["unseen"]["6"]["mean"] for s in range(4)]
    np.testing.assert_allclose([m[-1] for m in variant["sets"][0]["agent_seed_means"]], swept, rtol=1e-5)
    s = result["summary"]["vae"]
    assert s["difference_to_reference"] == 0 and len(s["seed_means"]) == 4
    low, high = s["interval_95"]
    assert low < s["mean_over_sets"] < high  # four seeds that differ: an interval with width
    capsys.readouterr()
    assert script("ablations").main(["--table", str(out)]) == 0
    assert "| identity | multistep | vae |" in capsys.readouterr().out


@pytest.mark.smoke  # two tiny variants compiled cold and evaluated: over 2 minutes on 2 cores (make smoke)
def test_ablations(tmp_path, capsys):
    out = tmp_path / "identity.json"
    args = ["identity", *TINY, "--variants", "vae", "none", "--seeds", "0", "1", "--eval-seeds", "1", "2",
            "--out", str(tmp_path / "runs"), "--json", str(out)]  # fmt: skip
    assert script("ablations").main(args) == 0
    result = read_json(out)
    assert (
        result["study"] == "identity" and result["reference"] == "vae" and list(result["variants"]) == ["vae", "none"]
    )
    none = result["variants"]["none"]
    assert none["config"]["identity"] == "none" and none["device"]["platform"] == "cpu"
    assert none["versions"]["jax"] and result["seconds"] > 0 and result["command"][1] == "identity"
    for s in result["summary"].values():
        assert len(s["unseen_mean_miss"]) == 2 and len(s["seed_means"]) == 2
        low, high = s["interval_95"]
        assert finite(s["mean_over_sets"], low, high) and low <= s["mean_over_sets"] <= high
        np.testing.assert_allclose(np.mean(s["seed_means"]), s["mean_over_sets"], rtol=1e-6)  # equal episodes per seed
    assert result["summary"]["vae"]["difference_to_reference"] == 0
    assert finite(
        result["summary"]["none"]["difference_to_reference"], *result["summary"]["none"]["difference_interval_95"]
    )
    capsys.readouterr()
    assert script("ablations").main(["--table", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| identity | multistep | none |" in table and "reference" in table


def test_tuning_refuses_refined_launches_without_a_miss_critic_before_training(tmp_path, capsys):
    args = ["--preset", "tiny", "--variants", "base", "--refine-steps", "3", "--out", str(tmp_path / "sweeps")]
    assert script("tuning").main(args) == 2
    assert "only with critic=miss" in capsys.readouterr().err and not (tmp_path / "sweeps").exists()
    fitted = [
        "--preset",
        "tiny",
        "--variants",
        "miss_critic_frame",
        "--fit-steps",
        "2",
        "--out",
        str(tmp_path / "sweeps"),
    ]
    assert script("tuning").main(fitted) == 2
    assert "they need --refine-steps" in capsys.readouterr().err
    assert script("tuning").main([*fitted, "--refine-steps", "3"]) == 2  # the VAE's state holds no plane to fit
    assert (
        "identity one of ('vae+estimate', 'estimate', 'privileged')" in capsys.readouterr().err
        and not (tmp_path / "sweeps").exists()
    )


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_tuning_evaluates_the_same_agents_with_refined_corrected_and_fitted_launches(tmp_path):
    out = tmp_path / "refined.json"
    args = ["--preset", "tiny", "--variants", "miss_critic_frame_privileged", "--seeds", "0", "--eval-seeds", "1", "2",
            "--refine-steps", "3", "--residual-width", "0.3", "--fit-steps", "2", "--fit-prior", "5",
            "--out", str(tmp_path / "sweeps"), "--json", str(out)]  # fmt: skip
    assert script("tuning").main(args) == 0
    variant = read_json(out)["variants"]["miss_critic_frame_privileged"]
    refined, corrected, fitted = (variant["evaluations"][k] for k in ("refined", "refined_residual", "fitted"))
    per_throw = {k: [s["agent_mean_miss"] for s in e["sets"]] for k, e in variant["evaluations"].items()}
    assert refined["changes"] == {"refine_steps": 3} and len(refined["sets"]) == 2
    assert finite(per_throw["refined"]) and per_throw["refined"] != [s["agent_mean_miss"] for s in variant["sets"]]
    assert corrected["changes"]["residual_width"] == 0.3 and finite(per_throw["refined_residual"])
    assert [fitted["changes"][k] for k in ("fit_steps", "fit_prior", "residual_width")] == [2, 5.0, 0.3]
    for plain, fixed, fit in zip(per_throw["refined"], per_throw["refined_residual"], per_throw["fitted"]):
        # no previous throw before the first, nor a plane to fit to it: the same miss, up to the
        # rounding of another compiled program
        assert fixed[0] == pytest.approx(plain[0], rel=1e-6) and fixed[1:] != plain[1:]
        assert fit[0] == pytest.approx(fixed[0], rel=1e-6) and fit[1:] != fixed[1:]


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_tuning_records_how_well_an_estimate_tells_unseen_and_training_planes(tmp_path):
    tuning = script("tuning")
    out = tmp_path / "estimate.json"
    args = ["--preset", "tiny", "--setting", "onestep", "--variants", "identity_estimate", "--seeds", "0",
            "--eval-seeds", "1", "2", "--out", str(tmp_path / "sweeps"), "--json", str(out)]  # fmt: skip
    assert tuning.main(args) == 0
    variant = read_json(out)["variants"]["identity_estimate"]
    unseen = np.asarray([s["estimate_error"] for s in variant["sets"]])
    train = np.asarray(variant["train"]["estimate_error"])
    assert unseen.shape == (2, 6) and train.shape == (6,) and np.all(unseen > 0) and np.all(train > 0)
    assert not np.allclose(unseen[0], unseen[1])  # each set's own planes


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_the_learner_study_switches_off_one_part_of_the_default_at_a_time(setting):
    """Each variant of the ``learner`` study is a valid config of the presets users run, the default
    itself among them, and differs from it only in its part (and what that part needs)."""
    from ppt.config import config_keys, configure, preset

    ablations = script("ablations")
    for name in ("fast", "cpu"):
        base = preset(name, setting)
        variants = ablations.study_variants("learner", base)
        assert variants["default"] == [] and len(variants) == 11
        flat = config_keys(base)
        for variant, overrides in variants.items():
            changed = config_keys(configure(name, setting, overrides))
            diff = {k for k in flat if flat[k] != changed[k]}
            assert diff == {o.split("=")[0] for o in overrides}, variant
        assert set(variants["no_estimate"]) == {"identity=vae", "bank_share=0", "planner.fit_steps=0"}
    # on a CPU the study runs the default learner at the tiny preset's sizes
    tiny = configure("tiny", setting, ablations.CPU_SIZES + ablations.TINY_LEARNER)
    assert tiny.identity == "vae+estimate" and tiny.critic == "miss" and tiny.bank_share and tiny.planner.fit_steps


def test_a_study_run_in_parts_joins_into_the_study_run_at_once(tmp_path, fake_record, capsys):
    """--join: variants from several runs, compared with the study's reference as if run together;
    runs that do not pair (other seeds) or that both hold a variant are refused."""
    base = {"study": "learner", "setting": "multistep", "preset": "fast", "sizes": [], "overrides": [],
            "seeds": [0, 1, 2], "eval_seeds": [4, 5], "seconds": 10.0, "command": ["ablations.py"]}  # fmt: skip

    def run(name, variants, **changes):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({**base, "reference": next(iter(variants)), "variants": variants, **changes}))
        return str(path)

    together = {"default": fake_record([4, 5]), "no_fit": fake_record([4, 5], shift=[0.1, 0.2, 0.3])}
    parts = [run("a", {"no_fit": together["no_fit"]}), run("b", {"default": together["default"]})]
    out = tmp_path / "joined.json"
    assert script("ablations").main(["--join", *parts, "--json", str(out)]) == 0
    joined = read_json(out)
    assert joined["reference"] == "default" and set(joined["variants"]) == {"default", "no_fit"}
    at_once = script("tuning").compare(together, "default")
    assert joined["summary"]["no_fit"]["difference_to_reference"] == pytest.approx(0.2)
    assert joined["summary"] == json.loads(json.dumps(at_once)) and joined["seconds"] == 20.0
    assert "| learner | multistep | no_fit |" in capsys.readouterr().out
    other_seeds = run("c", {"no_latents": fake_record([4, 5], seeds=(3, 4, 5))}, seeds=[3, 4, 5])
    twice = run("d", {"default": together["default"]})
    for files, message in (([parts[1], other_seeds], "differs"), ([parts[1], twice], "two of the files")):
        assert script("ablations").main(["--join", *files, "--json", str(tmp_path / "x.json")]) == 2
        assert message in capsys.readouterr().err
