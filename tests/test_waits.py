"""Every wait over a few seconds says what it does and shows that it goes on: the stages' running
count (a terminal) or heartbeat lines (a log), the periodic evaluations on the progress bar or in
the lines, and results.py's plan before it starts."""

import io
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from tqdm import tqdm

from ppt import host, oracle
from ppt.config import preset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import results  # noqa: E402


class Terminal(io.StringIO):
    def isatty(self):
        return True


@pytest.fixture
def fast_ticks(monkeypatch):
    monkeypatch.setattr(host, "HEARTBEAT", 0.05)
    monkeypatch.setattr(host, "TICK", 0.05)
    monkeypatch.setattr(host, "QUIET_WAIT", 0.05)


def test_a_stage_in_a_log_says_it_goes_on(fast_ticks, capsys):
    with host.stage("searching the best launch"):
        time.sleep(0.3)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "searching the best launch..." and lines[-1].startswith("  done in ")
    assert len(lines) >= 4 and all(line.startswith("  still searching the best launch: ") for line in lines[1:-1])


def test_a_stage_on_a_terminal_counts_on_one_line(fast_ticks, monkeypatch):
    screen = Terminal()
    monkeypatch.setattr(sys, "stdout", screen)
    with host.stage("compiling"):
        time.sleep(0.3)
    text = screen.getvalue()
    assert text.startswith("compiling...\n\r  0 s") and text.count("\r") >= 3
    assert text.endswith(" s\n") and "\r  done in " in text and text.count("\n") == 2


def test_a_quick_or_silent_stage_adds_nothing(capsys, fast_ticks):
    with host.stage("building"):
        pass
    with host.stage("filtering", tick=False):  # it prints its own lines
        time.sleep(0.2)
    assert [line for line in capsys.readouterr().out.splitlines() if "still" in line] == []


def test_only_the_innermost_wait_ticks(fast_ticks, capsys):
    with host.stage("outer"), host.stage("inner"):
        time.sleep(0.3)
    still = [line for line in capsys.readouterr().out.splitlines() if "still" in line]
    assert still and all("still inner" in line for line in still)


def _run(progress: bool):
    """The training loop on a chunk and an evaluation of plain Python, the evaluation 0.3 s long."""
    config = preset("tiny")  # an evaluation after every chunk of 2 steps

    def chunk(state):
        return state + 1, {"miss": np.ones(config.log_every, np.float32)}

    def evaluate(state):
        time.sleep(0.3)
        return {"train": np.zeros((4, 6)), "unseen": np.zeros((4, 6))}

    return host.run_chunks(config, chunk, evaluate, 0, 0, [], progress=progress)


def test_an_evaluation_without_a_bar_says_so_while_it_lasts(fast_ticks, capsys):
    assert _run(progress=False)[0] == preset("tiny").chunks
    lines = capsys.readouterr().out.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("step 2/"))
    assert lines[:first] and all(
        line.startswith("  evaluating at step 2 on the training and unseen planes: ") for line in lines[:first]
    ), lines


def test_an_evaluation_on_the_bar_counts_its_seconds(fast_ticks, monkeypatch):
    shown = []
    monkeypatch.setattr(tqdm, "set_postfix_str", lambda self, text="", refresh=True: shown.append(text))
    _run(progress=True)
    assert any(text.startswith("evaluating at step 2 on the training and unseen planes: ") for text in shown), shown


def test_the_results_plan_says_what_runs_and_about_how_long():
    config = preset("cpu")
    text = results.plan(config, [0, 1, 2], [1, 2, 3], "thorough", "cpu")
    per_set = results.search_throws(config, oracle.THOROUGH)
    assert f"training 3 seeds x {config.throws:,} throws ({3 * config.throws:,}; multistep) on cpu" in text
    assert f"3 sets of {config.evaluation.designs} unseen planes" in text and f"about {per_set:,} throws a set" in text
    assert " h of searching" in text and "--search cheap searches in about" in text
    pairs = config.evaluation.episodes * config.episode_throws
    assert results.search_throws(config, oracle.CHEAP) == config.evaluation.designs * 5 * 7 * 5 + pairs * 4
    assert "searching" not in results.plan(config, [0], [1], "none", "cpu")
