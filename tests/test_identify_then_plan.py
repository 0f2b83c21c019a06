"""experiments/identify_then_plan.py's report of a finished run: the table and the figures, from a
committed JSON (running the program is a GPU job, docs/identification.md)."""

from pathlib import Path

from tests.scripts import script

RUN = Path(__file__).parents[1] / "docs" / "identification" / "gpu_h100_set1_noiseless.json"


def test_a_finished_run_draws_its_figures_and_table(tmp_path, capsys):
    itp = script("identify_then_plan")
    assert itp.main(["--from-json", str(RUN), "--figures", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["miss_against_n.png", "parameter_error_against_n.png"]
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 1 | noiseless |")]
    assert len(rows) == 6  # n = 0..5
    assert "| 5 | 0.073 | 0.032 | 2.28 |" in rows[-1]
