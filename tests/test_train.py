"""Run folders, resume exactness (after SIGKILL, after Ctrl-C before any checkpoint), checkpoint
errors in one line, and quiet commands, on the tiny preset."""

import ast
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from ppt import render
from ppt import train as train_module
from ppt.config import from_dict, override, preset, read_config
from ppt.host import SPLITS, build_fleets, practice_source, run_keys, sample_plane_sets, unseen_fleet
from ppt.learn.config import ConfigError
from ppt.train import checkpoints, main, resume_command

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--preset", "tiny", "--no-progress", "episodes=12"]  # 18 steps: 9 chunks, a checkpoint each
QUIET = ["--no-progress", "--no-clip", "--no-best-launch"]  # runs other than the straight one film and search nothing
CLI = [sys.executable, "-m", "ppt.train"]
# python -m ppt.train with Ctrl-C's KeyboardInterrupt on even where the test runs as a shell's background
# job, whose children start with SIGINT ignored (Python then keeps it ignored).
CLI_WITH_CTRL_C = [sys.executable, "-c", "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
                   "runpy.run_module('ppt.train', run_name='__main__', alter_sys=True)"]  # fmt: skip
# Child processes share the tests' compilation cache (as under make test), so they compile little.
CACHE = Path(os.environ.get("JAX_COMPILATION_CACHE_DIR", ROOT / ".cache" / "jax")).resolve()
ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": str(CACHE)}
WARP = "Failed to import warp"


# The tests that compare with the straight run share one worker (make test: --dist loadgroup), so it runs once.
STRAIGHT = pytest.mark.xdist_group("straight")


def _run(args):
    assert main(args) == 0


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    """The straight tiny run, and the planes (their designs' vertices) it trained on, evaluated on
    per split, searched the best launch on and filmed, as handed to the compiled programs."""
    run = tmp_path_factory.mktemp("straight") / "run"
    flown = {"train": [], "unseen": [], "trained": [], "best_launch": [], "clip": []}
    compile_, make_train = train_module.Runner.compile, train_module.make_train
    best_launch_misses, clip = train_module.best_launch_misses, render.clip_after_training

    def note(name, fleet):
        flown[name].append(np.asarray(fleet.vertices))

    def compiled(self, state):
        programs = compile_(self, state)

        def recorded(split, program):
            def call(state, fleet, rng):
                note(split, fleet)
                return program(state, fleet, rng)

            return call

        return {k: recorded(k, p) if k in SPLITS else p for k, p in programs.items()}

    def noting(name, function, at):  # ``function``, noting its positional argument ``at`` (a fleet) first
        def call(*args, **kwargs):
            note(name, args[at])
            return function(*args, **kwargs)

        return call

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(train_module.Runner, "compile", compiled)
        patch.setattr(train_module, "make_train", noting("trained", make_train, 1))
        patch.setattr(train_module, "best_launch_misses", noting("best_launch", best_launch_misses, 1))
        patch.setattr(render, "clip_after_training", noting("clip", clip, 2))
        _run([*TINY, "--run-dir", str(run)])
    return run, flown


@pytest.fixture(scope="module")
def straight(straight_run):
    return straight_run[0]


@STRAIGHT
def test_run_folder_has_everything(straight):
    for name in ("config.json", "versions.json", "metrics.csv", "eval.csv", "timing.csv", "evaluation.md",
                 "evaluation.json", "figures/learning_curve.png", "figures/reward_per_throw.png"):  # fmt: skip
        assert (straight / name).exists(), name
    assert list((straight / "tensorboard").iterdir())
    assert [s for s, _ in checkpoints(straight)] == [14, 16, 18]  # train_module.KEEP_CHECKPOINTS = 3
    assert "paper reward" in (straight / "evaluation.md").read_text()
    phases = json.loads((straight / "timing.json").read_text())  # compile apart from run time
    assert {"planes", "compile", "train", "evaluate", "checkpoint", "best_launch", "clip"} <= set(phases)
    assert (straight / "figures" / "throws.gif").exists() or render.gl_problem()  # the end-of-run clip
    assert all(v >= 0 for v in phases.values()) and sum(v for k, v in phases.items() if k != "total") <= phases["total"]


@STRAIGHT
def test_the_run_evaluates_searches_and_films_the_unseen_planes_and_trains_on_the_others(straight_run):
    """By their designs: every evaluation of the unseen split, the best-launch search and the clip
    fly ``host.unseen_fleet``'s planes (``evaluation.seed``), the training split the planes the agent
    trains on (seed 0's, ``run_keys``), and the two sets differ."""
    run, flown = straight_run
    config = from_dict(json.loads((run / "config.json").read_text()))
    unseen = np.asarray(unseen_fleet(config).vertices)
    training = np.asarray(sample_plane_sets(config)[0].vertices)
    assert unseen.shape[0] == config.evaluation.designs and training.shape[0] == config.designs
    assert unseen.shape != training.shape or not np.array_equal(unseen, training)
    assert len(flown["unseen"]) == len(flown["train"]) == 9  # evaluation.every = 1: after each of the 9 chunks
    assert [len(flown[k]) for k in ("trained", "best_launch", "clip")] == [1, 1, 1]
    evaluated = training[: config.evaluation.designs]  # an evaluation flies a fleet's first evaluation.designs planes
    for name, planes in (("unseen", unseen), ("best_launch", unseen), ("clip", unseen), ("train", evaluated),
                         ("trained", training)):  # fmt: skip
        for vertices in flown[name]:
            np.testing.assert_array_equal(vertices, planes, err_msg=name)


def _scalar_steps(folder: Path) -> list[tuple[str, int]]:
    """(tag, step) of every scalar TensorBoard shows: event files in order, each purge (a
    SessionLog START at step p) hiding the earlier files' events at steps >= p."""
    from tensorboardX.proto.event_pb2 import Event, SessionLog

    shown = []
    for path in sorted(folder.glob("events.out.tfevents.*"), key=lambda p: int(p.name.split(".")[3])):
        data, offset = path.read_bytes(), 0
        while offset < len(data):  # TFRecord: length, its CRC, the record, its CRC
            (length,) = struct.unpack("<Q", data[offset : offset + 8])
            event = Event.FromString(data[offset + 12 : offset + 12 + length])
            offset += 16 + length
            if event.session_log.status == SessionLog.START:
                shown = [(tag, step) for tag, step in shown if step < event.step]
            shown += [(v.tag, event.step) for v in event.summary.value]
    return shown


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
@STRAIGHT
def test_resume_from_an_earlier_checkpoint_reproduces_the_run(straight, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(straight, run)
    for _, path in checkpoints(run)[1:]:
        shutil.rmtree(path)  # as if stopped after step 14
    _run(["--resume", str(run), *QUIET])
    assert (run / "metrics.csv").read_text() == (straight / "metrics.csv").read_text()
    assert (run / "eval.csv").read_text() == (straight / "eval.csv").read_text()
    timing = [line.split(",")[0] for line in (run / "timing.csv").read_text().splitlines()[1:]]
    assert timing == [str(s) for s in range(2, 19, 2)]  # no chunk twice
    shown = _scalar_steps(run / "tensorboard")
    assert len(shown) == len(set(shown)) and set(shown) == set(_scalar_steps(straight / "tensorboard"))


@pytest.mark.smoke  # a run with the estimator's bank compiles the default learner's programs (make smoke)
def test_a_run_with_a_bank_trains_on_the_bank_simulated_while_it_compiled(tmp_path, monkeypatch):
    """The default learner's run compiles from the bank's shapes while the bank is simulated
    (``practice_beside``), then trains on that bank: ``practice_source``'s, array for array; resumed
    from its first checkpoint it ends as it did straight."""
    banked = ["identity=vae+estimate", "history=2", "estimator.designs=3", "estimator.throws=4"]
    monkeypatch.setattr(train_module, "KEEP_CHECKPOINTS", 9)  # every checkpoint, the first among them
    handed = []
    start = train_module.Runner.start

    def noting(self, state, programs, data):
        handed.append(data.practice)
        return start(self, state, programs, data)

    monkeypatch.setattr(train_module.Runner, "start", noting)
    run = tmp_path / "run"
    _run([*TINY, *QUIET, *banked, "--run-dir", str(run)])
    config = read_config(run / "config.json")
    want = practice_source(config, build_fleets(config)[0])
    for got, expected in zip(jax.tree.leaves(handed[0]), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(got, expected)
    assert {"planes", "compile"} <= set(json.loads((run / "timing.json").read_text()))
    again = tmp_path / "again"
    shutil.copytree(run, again)
    for _, path in checkpoints(again)[1:]:
        shutil.rmtree(path)
    _run(["--resume", str(again), *QUIET])
    assert (again / "eval.csv").read_text() == (run / "eval.csv").read_text()
    assert len(handed) == 2 and all(
        np.array_equal(a, b) for a, b in zip(jax.tree.leaves(handed[1]), jax.tree.leaves(want), strict=True)
    )


@STRAIGHT
def test_corrupt_checkpoint_gives_one_line_and_earlier_ones_still_work(straight, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(straight, run)
    latest = checkpoints(run)[-1][1]
    for f in latest.rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    assert main(["--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and len(err.splitlines()) == 1, err
    assert "is corrupt" in err and "--from-step" in err and "[14, 16]" in err
    _run(["--resume", str(run), "--from-step", "16", *QUIET])
    assert "deletes the later checkpoints (step 18)" in capsys.readouterr().out
    assert (run / "metrics.csv").read_text() == (straight / "metrics.csv").read_text()


def test_resume_needs_a_run_folder(tmp_path, capsys):
    assert main(["--resume", str(tmp_path), "--no-progress"]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert main([*TINY, "--from-step", "4"]) == 2
    assert "needs --resume" in capsys.readouterr().err


@STRAIGHT
def test_ctrl_c_before_the_first_checkpoint_says_one_line_and_resume_completes(straight, tmp_path):
    run = tmp_path / "run"
    cmd = [
        *CLI_WITH_CTRL_C,
        *TINY,
        "--run-dir",
        str(run),
        "checkpoints.every=9",
        "checkpoints.seconds=0",
    ]  # one, at the end
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = []
    for line in proc.stdout:  # its first line, once config.json is written: all of the run is still to come
        out.append(line)
        if line.startswith("run folder"):
            proc.send_signal(signal.SIGINT)
            break
    out += proc.stdout.read()
    err = proc.stderr.read().strip()
    assert proc.wait() == 130 and not checkpoints(run)
    assert err.splitlines() == [
        f"interrupted; continue from step 0 (no checkpoint yet) with: {resume_command(run)}"  # the same interpreter
    ]
    assert WARP not in "".join(out) + err
    _run(["--resume", str(run), *QUIET])
    assert (run / "metrics.csv").read_text() == (straight / "metrics.csv").read_text()


@STRAIGHT
def test_sigkill_then_resume_gives_the_uninterrupted_metrics(straight, tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen([*CLI, *TINY, "--run-dir", str(run)], env=ENV, stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:  # the child's line for step 4 comes after that step's checkpoint is on disk
        if line.startswith("step 4/18") and "checkpoint saved" in line:
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait()
    killed_at = checkpoints(run)[-1][0]
    assert 4 <= killed_at < 18, "the run finished before it could be killed"
    _run(["--resume", str(run), *QUIET])  # in this process: the resume is the same code, one start-up less
    assert (run / "metrics.csv").read_text() == (Path(straight) / "metrics.csv").read_text()
    assert "best_launch" not in json.loads((run / "timing.json").read_text())  # --no-best-launch: no search
    assert "unseen_best_launch" not in json.loads((run / "evaluation.json").read_text())


def _first_import(path: Path) -> str | None:
    """Which a script imports first at top level: ppt, or MJX (whose import prints the probe)."""
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            if name == "ppt" or name.startswith("ppt."):
                return "ppt"
            if name.startswith("mujoco.mjx"):
                return "mujoco.mjx"
    return None


def test_no_command_prints_the_warp_probe():
    """ppt's import drops MJX's warp probe; a script that imported MJX before ppt would print it."""
    firsts = {s.name: _first_import(s) for s in sorted((ROOT / "experiments").glob("*.py"))}
    assert {name: first for name, first in firsts.items() if first != "ppt"} == {}
    out = subprocess.run([*CLI, "--help"], env=ENV, cwd=ROOT, capture_output=True, text=True, check=True)
    assert "usage" in out.stdout and WARP not in out.stdout + out.stderr


def test_each_draw_has_its_own_key():
    config = override(preset("tiny"), ["seed=0", "evaluation.seed=0"])  # every draw from seed 0
    keys = [np.asarray(k).tobytes() for k in (*run_keys(config), jax.random.PRNGKey(config.seed))]
    assert len(set(keys)) == len(keys)


def test_pretrained_vae_is_loaded_and_a_mismatched_one_is_refused(tmp_path, capsys):
    from ppt import checkpoint
    from ppt.host import load_vae
    from ppt.learn import vae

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
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "has vae.latent=4, this run vae.latent=3" in err, err


def test_a_pretrained_vae_on_positions_loads_only_where_the_run_sees_positions(tmp_path):
    from ppt import checkpoint
    from ppt.host import load_vae
    from ppt.learn import vae

    config = override(preset("tiny"), ["vae.parts=position"])
    points = config.flight.record_points
    trajectories = np.random.default_rng(0).normal(size=(4, points, 10)).astype(np.float32)
    state = vae.init(jax.random.PRNGKey(3), trajectories, np.ones((4, points), bool), config.vae)
    assert state.normalizer.mean.shape == (3,)
    checkpoint.save(tmp_path / "vae", state)
    loaded = load_vae(override(config, [f"vae_checkpoint={tmp_path / 'vae'}"]))
    np.testing.assert_array_equal(loaded.normalizer.mean, state.normalizer.mean)
    with pytest.raises(ConfigError, match=r"has vae.parts=position, this run vae.parts=all: set vae.parts=position"):
        load_vae(override(preset("tiny"), [f"vae_checkpoint={tmp_path / 'vae'}"]))
