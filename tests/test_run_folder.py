"""A run folder's files and a --run-dir that cannot be one: each fault is one line that names the file
and what is wrong, before anything is built, and nothing in the folder is deleted or rewritten."""

import json
import os
from pathlib import Path

import pytest

from ppt.config import preset, read_config, to_dict
from ppt.host import read_log, truncate_csv
from ppt.learn.config import ConfigError
from ppt.train import main

METRICS = "step,throws,miss\n2,8,1.5\n4,16,1.25\n"


def _snapshot(folder: Path) -> dict[str, bytes | None]:
    """Every path under ``folder`` and its bytes (None for a folder)."""
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None for p in sorted(folder.rglob("*"))}


@pytest.fixture
def run(tmp_path) -> Path:
    """A run folder of the tiny preset with two checkpoints' folders and a metrics log."""
    folder = tmp_path / "run"
    for step in (4, 8):
        (folder / "checkpoints" / f"step_{step:08d}").mkdir(parents=True)
        (folder / "checkpoints" / f"step_{step:08d}" / "state").write_text("arrays")
    (folder / "config.json").write_text(json.dumps(to_dict(preset("tiny")), indent=2))
    (folder / "metrics.csv").write_text(METRICS)
    return folder


def _one_line_error(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert "Traceback" not in captured.out
    return lines[0]


@pytest.mark.parametrize(
    "content, says",
    [
        ("half", "is not valid JSON ("),
        ("{}", "lacks the settings setting, history, identity and "),
        ('{"setting": "multistep"}', "lacks the settings"),
        ("[1, 2]", "holds a JSON list, not a run's config"),
        (b"\xff\xfe\x00garbage", "is not text"),
        ("bad envs", "envs must be an integer, got 'four'"),
    ],
)
def test_a_bad_config_json_is_one_line_that_names_it_and_deletes_nothing(run, capsys, content, says):
    path = run / "config.json"
    whole = path.read_text()
    if content == "half":
        path.write_text(whole[: len(whole) // 2])
    elif content == "bad envs":
        path.write_text(json.dumps({**json.loads(whole), "envs": "four"}))
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    before = _snapshot(run)
    line = _one_line_error(capsys, ["--resume", str(run), "--no-progress"])
    assert str(path) in line and says in line, line
    assert _snapshot(run) == before


def test_a_config_json_that_is_a_folder_is_one_line(run, capsys):
    (run / "config.json").unlink()
    (run / "config.json").mkdir()
    line = _one_line_error(capsys, ["--resume", str(run), "--no-progress"])
    assert f"{run / 'config.json'} cannot be read: Is a directory" in line


def test_a_whole_config_json_reads_back(run):
    assert read_config(run / "config.json") == preset("tiny")


def test_from_step_names_the_steps_there_are(run, capsys):
    before = _snapshot(run)
    line = _one_line_error(capsys, ["--resume", str(run), "--from-step", "6", "--no-progress"])
    assert "--from-step 6: no checkpoint of that step" in line and "its checkpoints are of steps 4, 8" in line, line
    assert str(run / "checkpoints") in line
    assert _snapshot(run) == before
    for step in (4, 8):
        os.rename(run / "checkpoints" / f"step_{step:08d}", run / f"moved_{step}")
    assert "it holds none yet" in _one_line_error(capsys, ["--resume", str(run), "--from-step", "4"])


@pytest.mark.parametrize(
    "log, says",
    [
        ("step,throws,miss\n2,8,1.5\nnot,a,row,at all\n4,16,1.25\n", "metrics.csv: line 3 is not a row of this log"),
        ("when,what\n1,2\n", "metrics.csv has no step column"),
    ],
)
def test_a_log_that_is_not_one_is_one_line_and_stays_as_it_is(run, capsys, log, says):
    (run / "metrics.csv").write_text(log)
    before = _snapshot(run)
    line = _one_line_error(capsys, ["--resume", str(run), "--no-progress"])
    assert says in line and str(run / "metrics.csv") in line, line
    assert _snapshot(run) == before


def test_a_log_row_cut_off_by_a_kill_is_dropped(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text(METRICS + "6,2")  # the kill came in the middle of step 6's row
    assert read_log(path)[-1] == ["4", "16", "1.25"]
    truncate_csv(path, 8)
    assert path.read_text().splitlines() == METRICS.splitlines()


def _unwritable_run_dirs(tmp_path: Path) -> list[tuple[Path, str]]:
    a_file = tmp_path / "a_file"
    a_file.write_text("kept")
    cases = [(a_file, f"{a_file} is a file, not a folder"), (a_file / "run", f"{a_file} is a file, not a folder")]
    if Path("/proc/self").is_dir():
        cases.append((Path("/proc/ppt-run"), "/proc takes no new folders"))
    if Path("/sys/kernel").is_dir():
        cases.append((Path("/sys/kernel/ppt-run"), "cannot hold a run: "))
    return cases


def test_a_run_dir_that_cannot_be_one_is_one_line_naming_it(tmp_path, capsys):
    for run_dir, says in _unwritable_run_dirs(tmp_path):
        line = _one_line_error(capsys, ["--preset", "tiny", "--no-progress", "--run-dir", str(run_dir)])
        assert line.startswith(f"error: --run-dir {run_dir} cannot hold a run: ") and says in line, line
        assert not run_dir.exists() or run_dir.is_file()
    assert (tmp_path / "a_file").read_text() == "kept"


def test_read_config_refuses_what_no_run_wrote(tmp_path):
    path = tmp_path / "config.json"
    path.write_text('{"setting": "onestep", "sac": {}}')
    with pytest.raises(ConfigError, match=r"lacks the settings history, identity, designs and \d+ more"):
        read_config(path)
