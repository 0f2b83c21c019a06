"""The scripts of experiments/notebook/, which only the notebook's probes ran (docs/notebook/): each
still runs as a script from the repository's root, importing the experiments/ scripts it needs, and
reads the JSONs and sweep folders the notebook quotes."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.scripts import finite, read_json, script

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "experiments" / "notebook"
sys.path.insert(0, str(NOTEBOOK))


@pytest.mark.smoke  # a Python start and a JAX import per script (make smoke)
@pytest.mark.parametrize("name", sorted(p.name for p in NOTEBOOK.glob("*.py")))
def test_each_notebook_script_runs_as_a_script_from_the_root(name):
    run = subprocess.run([sys.executable, str(NOTEBOOK / name), "--help"], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "usage:" in run.stdout


def _eval_csv(folder: Path, rows: list[tuple]) -> None:
    folder.mkdir(parents=True)
    lines = ["step,throws,split,throw_number,mean,std"] + [",".join(map(str, r)) for r in rows]
    (folder / "eval.csv").write_text("\n".join(lines) + "\n")


def test_paired_takes_each_seeds_last_unseen_evaluation_of_the_last_throw(tmp_path):
    paired = script("paired")
    for sweep, misses in (("a", [1.0, 2.0, 4.0]), ("b", [2.0, 3.0, 6.0])):
        for seed, miss in enumerate(misses):
            _eval_csv(tmp_path / sweep / f"seed_{seed}", [
                (4, 8, 1, 1, -9.0, 0), (4, 8, 1, 2, -9.0, 0),  # an earlier evaluation
                (8, 16, 0, 2, -7.0, 0),  # the training planes
                (8, 16, 1, 1, -5.0, 0), (8, 16, 1, 2, -miss, 0),
            ])  # fmt: skip
    got = paired.paired(tmp_path / "a", tmp_path / "b")
    assert got["seeds"] == ["seed_0", "seed_1", "seed_2"] and got["a_miss"] == [1.0, 2.0, 4.0]
    np.testing.assert_allclose(got["difference"], [-1.0, -1.0, -2.0])
    half = 4.302652729911275 * np.std([-1.0, -1.0, -2.0], ddof=1) / np.sqrt(3)
    np.testing.assert_allclose(got["difference_95"], [-4 / 3 - half, -4 / 3 + half])
    np.testing.assert_allclose(got["relative_change"], (-4 / 3) / (11 / 3))
    _eval_csv(tmp_path / "c" / "seed_7", [(8, 16, 1, 1, -1.0, 0)])
    with pytest.raises(ValueError, match="different seeds"):
        paired.paired(tmp_path / "a", tmp_path / "c")
    assert paired.main([str(tmp_path / "a"), str(tmp_path / "missing")]) == 2


def test_paired_reads_results_and_tuning_records_each_seed_averaged_over_the_sets(tmp_path, fake_record):
    paired = script("paired")

    def write(name, data):
        (tmp_path / name).write_text(json.dumps(data))
        return tmp_path / name

    results = write("results.json", fake_record([1, 2], shift=[0.5, 2.5], seeds=[0, 1]))  # per seed 2 and 4 m
    fitted = write("fitted.json", fake_record([1, 2], shift=[0.5, 2.5], seeds=[0, 1], changes={"fitted": {}}))
    for name, seed, shift in (("t0.json", 0, -0.5), ("t1.json", 1, 0.5)):  # per seed 1 and 2 m, refined half that
        variant = {**fake_record([1, 2], shift=shift, seeds=[seed], changes={"refined": {}}), "overrides": []}
        write(name, {"seeds": [seed], "eval_seeds": [1, 2], "variants": {"v": variant}})
    joined = f"{tmp_path / 't0.json'}#v+{tmp_path / 't1.json'}#v"
    got = paired.paired(joined, results)
    assert got["seeds"] == ["seed_0", "seed_1"] and got["eval_seeds"] == [1, 2]
    np.testing.assert_allclose(got["b_miss"], [2.0, 4.0])
    np.testing.assert_allclose(got["a_miss"], [1.0, 2.0])
    np.testing.assert_allclose(got["difference"], [-1.0, -2.0])
    np.testing.assert_allclose(paired.paired(joined, fitted)["b_miss"], [1.0, 2.0])  # the launches its summary scores
    with pytest.raises(ValueError, match="repeats seeds"):
        paired.paired(f"{tmp_path / 't0.json'}#v+{tmp_path / 't0.json'}#v", results)
    refined = paired.paired(f"{tmp_path / 't0.json'}#v/refined+{tmp_path / 't1.json'}#v/refined", joined)
    np.testing.assert_allclose(refined["a_miss"], [0.5, 1.0])
    with pytest.raises(ValueError, match="no 'refined_residual' evaluation"):  # tuning.py without --residual-width
        paired.paired(f"{tmp_path / 't0.json'}#v/refined_residual", results)
    with pytest.raises(ValueError, match="no variant 'x'"):
        paired.paired(f"{tmp_path / 't0.json'}#x", results)
    with pytest.raises(ValueError, match="name a variant"):
        paired.paired(tmp_path / "t0.json", results)
    other_sets = write("other_sets.json", fake_record([1, 3], shift=[0.5, 2.5], seeds=[0, 1]))
    with pytest.raises(ValueError, match="different sets"):
        paired.paired(joined, other_sets)
    assert paired.main([str(write("other.json", {"sets": [{"eval_seed": 1}]})), str(results)]) == 2


PAIRED = sorted(p.relative_to(ROOT) for p in (ROOT / "docs").rglob("*paired*.json"))


@pytest.mark.parametrize("path", PAIRED, ids=str)
def test_paired_gives_every_committed_pairing_again_from_the_files_it_names(path, monkeypatch):
    """The notebook's pairings, of sweep folders, results JSONs and tuning variants written before
    the record (``record.load`` reads them into it), come out as committed."""
    monkeypatch.chdir(ROOT)  # the files name their runs from the repository's root
    committed = read_json(ROOT / path)
    got = script("paired").paired(committed["a"], committed["b"])
    assert got["seeds"] == committed["seeds"] and got["eval_seeds"] == committed.get("eval_seeds")  # older: none
    for key in ("a_miss", "b_miss", "difference", "difference_95"):
        np.testing.assert_allclose(got[key], committed[key], rtol=1e-12, err_msg=key)


@pytest.mark.xdist_group("tiny_sweep")
def test_paired_reads_a_sweeps_own_evaluations(tiny_sweep, tmp_path):
    paired = script("paired")
    out = tmp_path / "paired.json"
    assert paired.main([str(tiny_sweep), str(tiny_sweep), "--json", str(out)]) == 0
    got = read_json(out)
    swept = [-read_json(tiny_sweep / f"seed_{s}" / "evaluation.json")["unseen"]["6"]["mean"] for s in range(4)]
    np.testing.assert_allclose(got["a_miss"], swept, rtol=1e-5)
    assert got["difference"] == [0.0] * 4


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_identification(tmp_path):
    out = tmp_path / "identification.json"
    args = ["--preset", "tiny", "--pools", "4", "estimator.throws=6", "--steps", "20", "--batch", "8", "--repeats", "1"]
    assert script("identification").main([*args, "--eval-seeds", "1", "2", "--json", str(out)]) == 0
    (row,) = read_json(out)["rows"]
    assert row["pool"] == 4 and sorted(row["error_unseen"]) == ["1", "2"]
    assert len(row["error_unseen_mean"]) == len(row["error_pool_fresh"]) == 6  # 0..5 throws held (tiny: n = 5)
    assert len(row["unseen_explained_per_parameter"]) == 16
    assert finite(row["final_loss"], row["error_unseen_mean"], row["error_pool_fresh"])
