"""Run folders, resume exactness (also after SIGKILL) and checkpoint errors, on the tiny preset."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ppt.train import checkpoints, main

TINY = ["--preset", "tiny", "--no-progress", "episodes=12"]  # 18 steps: 9 chunks, a checkpoint each


def _run(args):
    assert main(args) == 0


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    run = tmp_path_factory.mktemp("straight") / "run"
    _run([*TINY, "--run-dir", str(run)])
    return run


def test_run_folder_has_everything(straight):
    for name in ("config.json", "versions.json", "metrics.csv", "eval.csv", "timing.csv", "evaluation.md",
                 "evaluation.json", "figures/learning_curve.png", "figures/reward_per_throw.png"):  # fmt: skip
        assert (straight / name).exists(), name
    assert list((straight / "tensorboard").iterdir())
    assert [s for s, _ in checkpoints(straight)] == [14, 16, 18]  # keep_checkpoints = 3
    assert "paper reward" in (straight / "evaluation.md").read_text()


def test_resume_from_an_earlier_checkpoint_reproduces_the_run(straight, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(straight, run)
    for _, path in checkpoints(run)[1:]:
        shutil.rmtree(path)  # as if stopped after step 14
    _run(["--resume", str(run), "--no-progress"])
    assert (run / "metrics.csv").read_text() == (straight / "metrics.csv").read_text()
    assert (run / "eval.csv").read_text() == (straight / "eval.csv").read_text()


def test_corrupt_checkpoint_gives_a_clear_error_and_earlier_ones_still_work(straight, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(straight, run)
    latest = checkpoints(run)[-1][1]
    for f in latest.rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    assert main(["--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "corrupt" in err and "--from-step" in err and "[14, 16]" in err
    _run(["--resume", str(run), "--from-step", "16", "--no-progress"])
    assert (run / "metrics.csv").read_text() == (straight / "metrics.csv").read_text()


def test_resume_needs_a_run_folder_with_checkpoints(tmp_path, capsys):
    assert main(["--resume", str(tmp_path), "--no-progress"]) == 2
    assert "not a run folder" in capsys.readouterr().err


def test_sigkill_then_resume_gives_the_uninterrupted_metrics(straight, tmp_path):
    run = tmp_path / "run"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    cmd = [sys.executable, "-m", "ppt.train", *TINY, "--run-dir", str(run)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not [s for s, _ in checkpoints(run) if s >= 4]:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = checkpoints(run)[-1][0]
    assert killed_at < 18, "the run finished before it could be killed"
    resumed = subprocess.run([sys.executable, "-m", "ppt.train", "--resume", str(run), "--no-progress"], env=env,
                             capture_output=True, text=True)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert (run / "metrics.csv").read_text() == (Path(straight) / "metrics.csv").read_text()


def test_pretrained_vae_is_loaded_and_a_mismatched_one_is_refused(tmp_path, capsys):
    import jax
    import numpy as np

    from ppt import checkpoint, vae
    from ppt.config import override, preset
    from ppt.train import load_vae

    config = preset("tiny")
    points = config.flight.record_points
    trajectories = np.random.default_rng(0).normal(size=(4, points, 10)).astype(np.float32)
    state = vae.init(jax.random.PRNGKey(3), trajectories, np.ones((4, points), bool), config.vae)
    checkpoint.save(tmp_path / "vae", state)
    loaded = load_vae(override(config, [f"vae_checkpoint={tmp_path / 'vae'}"]))
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(state)):
        np.testing.assert_array_equal(a, b)
    wrong = [f"vae_checkpoint={tmp_path / 'vae'}", "vae.latent=3"]
    assert main([*TINY, "--run-dir", str(tmp_path / "run"), *wrong]) == 2
    assert "does not match" in capsys.readouterr().err
