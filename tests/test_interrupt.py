"""Ctrl-C during training: one line that says how to resume, with the interpreter that ran, and no
half-written checkpoint; a Ctrl-C that comes while orbax writes waits for the checkpoint to be whole."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from ppt import checkpoint
from ppt.config import preset
from ppt.train import Runner, checkpoints, interrupted, resume_command

ROOT = Path(__file__).resolve().parents[1]
# Ctrl-C's KeyboardInterrupt on even where the tests run as a shell's background job, whose children
# start with SIGINT ignored (Python then keeps it ignored).
CTRL_C_ON = "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
CLI_WITH_CTRL_C = [
    sys.executable,
    "-c",
    CTRL_C_ON + "runpy.run_module('ppt.train', run_name='__main__', alter_sys=True)",
]


@pytest.fixture
def ctrl_c_raises():
    """Python's own SIGINT handler for the test (a background job's tests start with SIGINT ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _interrupt_when_written(folder: Path, sent: threading.Event, stop: threading.Event) -> None:
    """SIGINT to this process the moment orbax starts a checkpoint in ``folder``."""
    while not stop.is_set():
        if checkpoint.unfinished(folder):
            os.kill(os.getpid(), signal.SIGINT)
            sent.set()
            return
        time.sleep(0.0002)


def test_ctrl_c_in_a_block_is_delivered_when_it_ends(ctrl_c_raises):
    after = []
    with pytest.raises(KeyboardInterrupt), checkpoint.uninterrupted():
        signal.raise_signal(signal.SIGINT)
        after.append("the block went on")
        with checkpoint.uninterrupted():  # nested: held until the outer block ends
            pass
        after.append("past the inner block")
    assert after == ["the block went on", "past the inner block"]
    with checkpoint.uninterrupted():  # nothing pending afterwards
        pass


def test_ctrl_c_during_a_save_stops_after_a_whole_checkpoint(tmp_path, ctrl_c_raises):
    tree = {f"layer_{i}": jnp.full((512, 512), float(i)) for i in range(24)}  # 24 MiB: a save of a fraction of a second
    sent, stop = threading.Event(), threading.Event()
    watcher = threading.Thread(target=_interrupt_when_written, args=(tmp_path, sent, stop))
    watcher.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            checkpoint.save(tmp_path / "step_00000002", tree)
    finally:
        stop.set()
        watcher.join()
    assert sent.is_set(), "the save ended before the signal could be sent"
    assert not checkpoint.unfinished(tmp_path)
    back = checkpoint.load(tmp_path / "step_00000002", tree)
    np.testing.assert_array_equal(back["layer_23"], tree["layer_23"])


def test_the_resume_command_names_the_interpreter_that_ran(tmp_path):
    command = resume_command(tmp_path / "my run")
    python = command.split(" -m ")[0]
    assert Path(python).resolve() == Path(sys.executable).resolve()
    assert command.endswith(f"-m ppt.train --resume '{tmp_path / 'my run'}'")
    (tmp_path / "config.json").write_text("{}")
    assert interrupted(tmp_path).endswith(f"with: {resume_command(tmp_path)}")


def test_a_resume_removes_a_checkpoint_cut_off_while_written(tmp_path, capsys):
    cut = tmp_path / "checkpoints" / "step_00000004.orbax-checkpoint-tmp"
    (cut / "state").mkdir(parents=True)
    state, step = Runner(preset("tiny"), tmp_path, None, None).restore()
    assert (state, step) == (None, 0) and not cut.exists()
    assert "removing step_00000004.orbax-checkpoint-tmp" in capsys.readouterr().out


def test_ctrl_c_while_a_checkpoint_is_written_prints_one_line_and_leaves_no_partial_checkpoint(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # where the child runs, so that both name the interpreter alike
    run = tmp_path / "run"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    cmd = [*CLI_WITH_CTRL_C, "--preset", "tiny", "--no-progress", "episodes=400", "--run-dir", str(run)]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reader = threading.Thread(target=lambda: out.append(proc.stdout.read()))  # the pipe must not fill
    out: list[str] = []
    reader.start()
    folder, deadline = run / "checkpoints", time.monotonic() + 240
    while proc.poll() is None and time.monotonic() < deadline:
        if folder.is_dir() and checkpoint.unfinished(folder):
            proc.send_signal(signal.SIGINT)  # orbax has begun a checkpoint: Ctrl-C in the middle of it
            break
        time.sleep(0.0002)
    err = proc.communicate(timeout=120)[1]
    reader.join()
    assert proc.returncode == 130, (proc.returncode, err[-3000:])
    done = checkpoints(run)
    assert done and not checkpoint.unfinished(folder)
    assert err.splitlines() == ["", f"interrupted; continue from step {done[-1][0]} with: {resume_command(run)}"], err
    assert "Traceback" not in out[0] and "Error" not in out[0]


SLOW_GARBAGE = """
import gc
import time


class Slow:
    def __del__(self):
        time.sleep(7)  # longer than the 5 s execnet waits for a worker that reported it was done


def test_leaves_garbage_whose_collection_is_slow():
    gc.disable()  # kept for the last collection
    slow = Slow()
    slow.cycle = slow
"""


@pytest.mark.smoke  # two pytest sessions with a worker each, 7 s of garbage collection in each
def test_a_worker_collects_its_garbage_before_it_reports_done(tmp_path):
    """execnet sends a SIGINT to an xdist worker still running 5 s after it reported its results; a slow
    last garbage collection (pytest's, at unconfigure) then met a KeyboardInterrupt, which a passing run
    printed as a PytestUnraisableExceptionWarning. tests/conftest.py collects before the report."""
    (tmp_path / "test_slow_garbage.py").write_text(SLOW_GARBAGE)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    pytest_run = [sys.executable, "-m", "pytest", "-n", "1", "-p", "no:cacheprovider", "-q", "test_slow_garbage.py"]

    def run(*plugins: str) -> str:
        proc = subprocess.run(
            [*pytest_run, *plugins], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 0 and "1 passed" in proc.stdout, proc.stdout + proc.stderr
        return proc.stdout + proc.stderr

    without = run()  # the mechanism: pytest's own final collection interrupted
    assert "PytestUnraisableExceptionWarning" in without and "KeyboardInterrupt" in without, without
    with_ours = run("-p", "tests.conftest")
    assert "Unraisable" not in with_ours and "KeyboardInterrupt" not in with_ours, with_ours
