"""Train an agent: ``python -m ppt.train [--setting S] [--preset P] [key=value ...]``.

The command line around ``ppt.host``'s loop: it builds the fleets, runs compiled chunks of
training steps, and per chunk appends metrics (``metrics.csv``, TensorBoard), evaluates on the
training and the unseen planes every ``evaluation.every`` chunks (``eval.csv``), and checkpoints the
whole train state every ``checkpoints.every`` chunks and before ``checkpoints.seconds`` pass
without one (``checkpoints/step_*``, orbax). A run folder holds
``config.json`` (resolved), ``versions.json``, those files, ``figures/`` and, at the end,
``evaluation.md``/``evaluation.json``.

``--resume RUN_DIR`` restores the latest checkpoint (or ``--from-step``; a run stopped before its
first checkpoint starts again from step 0), drops the log rows and TensorBoard events written
after it, and continues; on CPU the result is identical to an uninterrupted run. Wall times go to
``timing.csv`` so that ``metrics.csv`` stays exactly reproducible.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import functools
import shlex
import shutil
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ppt import checkpoint, render, report
from ppt.checkpoint import checkpoints
from ppt.config import PRESETS, configure, default_preset, keys_help, read_config, split_overrides, to_dict
from ppt.host import (
    SPLITS,
    Clock,
    CSVLog,
    RunLog,
    best_launch_misses,
    bound,
    build_fleets,
    compile_together,
    default_search,
    first_of_shapes,
    load_vae,
    lowered_training,
    practice_beside,
    read_log,
    run_chunks,
    run_keys,
    sample_plane_sets,
    stage,
    truncate_csv,
)
from ppt.learn.config import SETTINGS, ConfigError, TrainConfig
from ppt.learn.learner import TrainData, Trainer, make_train
from ppt.learn.updates import TrainState
from ppt.sim.model import Fleet
from ppt.versions import versions

# The library functions that moved to ppt.host and ppt.config stay importable from here.
__all__ = ["SPLITS", "Runner", "build_fleets", "checkpoints", "default_preset", "load_vae", "main", "sample_plane_sets"]

LOGS = ("metrics.csv", "eval.csv", "timing.csv")
KEEP_CHECKPOINTS = 3  # the latest checkpoints a run folder keeps


def check_step(run_dir: Path, step: int) -> None:
    """A ``ConfigError`` that lists the checkpoints ``run_dir`` holds, unless one is of ``step``."""
    steps = [s for s, _ in checkpoints(run_dir)]
    if step not in steps:
        held = f"its checkpoints are of steps {', '.join(map(str, steps))}" if steps else "it holds none yet"
        raise ConfigError(f"--from-step {step}: no checkpoint of that step in {Path(run_dir) / 'checkpoints'}; {held}")


def start_folder(run_dir: Path, config: TrainConfig) -> None:
    """A new run's folder with its ``config.json`` and ``versions.json``, or a one-line ``ConfigError``
    that says why ``run_dir`` cannot be one (a file, under a file, not writable)."""
    try:
        report.write_json(run_dir / "config.json", to_dict(config))
        report.write_json(run_dir / "versions.json", versions())
    except OSError as err:
        raise ConfigError(f"--run-dir {run_dir} cannot hold a run: {folder_problem(run_dir, err)}") from None


def folder_problem(path: Path, err: OSError) -> str:
    """What an ``OSError`` met while writing under ``path`` says, in words: the file in the way, or the error's own."""
    for folder in (path, *path.parents):
        if folder.exists() and not folder.is_dir():
            return f"{folder} is a file, not a folder"
        if folder.is_dir() and err.errno == errno.ENOENT:  # /proc: a folder that makes no new ones
            return f"{folder} takes no new folders ({err.strerror})"
    where = f" ({err.filename})" if err.filename and Path(err.filename) != path else ""
    return f"{err.strerror or type(err).__name__}{where}"


class Runner:
    """One run folder and the compiled programs that advance it."""

    def __init__(
        self,
        config: TrainConfig,
        run_dir: Path,
        trainer: Trainer,
        fleets: tuple[Fleet, Fleet],
        clock: Clock | None = None,
    ):
        self.config, self.run_dir, self.trainer, self.fleets = config, Path(run_dir), trainer, fleets
        self.eval_rng = run_keys(config).evaluation
        self.clock = Clock() if clock is None else clock

    @functools.cached_property
    def eval_fleets(self) -> tuple[Fleet, Fleet]:
        """The fleets an evaluation flies: an evaluation flies a fleet's first ``evaluation.designs`` planes,
        so the training store cut to them has the unseen fleet's shapes and one compiled evaluation
        serves both splits."""
        evaluated = jnp.arange(min(self.fleets[0].num_designs, self.config.evaluation.designs))
        return self.fleets[0].take(evaluated), self.fleets[1]

    def save(self, state: TrainState, step: int) -> None:
        """Checkpoint ``step`` and drop those beyond ``KEEP_CHECKPOINTS``; a Ctrl-C meanwhile stops
        the run after both (``checkpoint.uninterrupted``)."""
        folder = self.run_dir / "checkpoints"
        with checkpoint.uninterrupted():
            folder.mkdir(exist_ok=True)
            checkpoint.save(folder / f"step_{step:08d}", state)
            for _, old in checkpoints(self.run_dir)[:-KEEP_CHECKPOINTS]:
                shutil.rmtree(old)

    def restore(self, from_step: int | None = None) -> tuple[TrainState | None, int]:
        """The checkpointed state to continue from and its step; (None, 0) where the run stopped
        before its first checkpoint. Later checkpoints and log rows are dropped."""
        found = checkpoints(self.run_dir)
        if from_step is not None:
            check_step(self.run_dir, from_step)
            found = [c for c in found if c[0] == from_step]
        for name in LOGS:  # each log readable before anything is deleted
            read_log(self.run_dir / name)
        if not found:
            print(f"no checkpoint in {self.run_dir}: starting again from step 0", flush=True)
            state, step = None, 0
        else:
            step, path = found[-1]
            try:
                state = checkpoint.load(
                    path, jax.eval_shape(self.trainer.init, jax.random.PRNGKey(0), self.trainer.data)
                )
            except checkpoint.CheckpointError as err:
                earlier = [s for s, _ in checkpoints(self.run_dir) if s < step]
                hint = f"; earlier checkpoints: steps {earlier}, resume one with --from-step" if earlier else ""
                raise ConfigError(f"{err}{hint}") from err
        for cut in checkpoint.unfinished(self.run_dir / "checkpoints"):  # a save that SIGKILL or a crash cut off
            print(f"removing {cut.name}, a checkpoint cut off while it was written", flush=True)
            shutil.rmtree(cut)
        later = [(s, p) for s, p in checkpoints(self.run_dir) if s > step]
        if later:  # the resumed run rewrites them (a corrupt one among them)
            names = ", ".join(f"step {s}" for s, _ in later)
            print(f"resuming from step {step} deletes the later checkpoints ({names})", flush=True)
            for _, stale in later:
                shutil.rmtree(stale)
        for name in LOGS:
            truncate_csv(self.run_dir / name, step)
        return state, step

    def compile(self, state: TrainState | None) -> dict:
        """The compiled programs: the chunk and the evaluations, and the initial state's where
        ``state`` is None (none restored). They compile for the trainer's data as it stands, which
        may be shapes alone (``practice_beside``): ``start`` runs them on the data."""
        with (
            self.clock.phase("compile"),
            stage("compiling the training step and the evaluation (cached after the first time)"),
        ):
            lowered, like = lowered_training(self.trainer, jax.random.PRNGKey(self.config.seed), state)
            fleets = dict(zip(SPLITS, self.eval_fleets))
            sharing = first_of_shapes(fleets)  # one program where the splits' shapes agree
            for split in dict.fromkeys(sharing.values()):
                lowered[split] = jax.jit(self.trainer.evaluate).lower(like, fleets[split], self.eval_rng)
            programs = compile_together(lowered)
        return {**programs, **{split: programs[first] for split, first in sharing.items()}}

    def start(self, state: TrainState | None, programs: dict, data: TrainData) -> TrainState:
        """Hand the trainer its data (the bank once simulated) and return the state to train from:
        ``state``, or the initial state where none was restored."""
        self.trainer = self.trainer._replace(data=data)
        if state is None:
            with self.clock.phase("compile"), stage("building the initial state", tick=False):
                state = jax.block_until_ready(programs["init"](jax.random.PRNGKey(self.config.seed), data))
        return state

    def evaluate(self, programs: dict, state: TrainState) -> dict[str, np.ndarray]:
        """Rewards (episodes, throws) on the training and the unseen planes."""
        return {
            split: np.asarray(programs[split](state, fleet, self.eval_rng))
            for split, fleet in zip(SPLITS, self.eval_fleets)
        }

    def run(self, state: TrainState, step: int, programs: dict, resumed: bool, progress: bool = True):
        """Train from ``step`` to the end; returns the final state and its evaluation rewards."""
        log = RunLog(self.run_dir, self.config.envs, resumed_at=step if resumed else None)
        evaluate = functools.partial(self.evaluate, programs)
        try:
            chunk = bound(programs["chunk"], self.trainer.data)
            return run_chunks(self.config, chunk, evaluate, state, step, [log], save=self.save,
                              timing=CSVLog(self.run_dir / "timing.csv"), progress=progress, clock=self.clock)  # fmt: skip
        finally:
            log.close()

    def finish(self, rewards: dict, best_launch: bool = True) -> dict:
        """The final evaluation's tables, beside the best launch on the same unseen planes and
        targets (unless ``best_launch`` is off), and the run's figures."""
        summary = {split: report.summarize(r) for split, r in rewards.items()}
        table = report.evaluation_table(self.config.setting, self.config.history, summary["unseen"])
        if best_launch:
            with (
                self.clock.phase("best_launch"),
                stage("searching the best launch for each unseen plane and target (what the planes allow)"),
            ):
                best = best_launch_misses(self.config, self.fleets[1], self.eval_rng, default_search())
            summary["unseen_best_launch"] = report.summarize(-best)
            table += "\n\nBest launch on the same unseen planes and targets (an achievable miss, metres): " + ", ".join(
                f"throw {t}: {-s['mean']:.4f}" for t, s in summary["unseen_best_launch"].items()
            )
        report.write_json(self.run_dir / "evaluation.json", summary)
        (self.run_dir / "evaluation.md").write_text(
            f"# Evaluation on {self.config.evaluation.designs} unseen planes, {self.config.evaluation.episodes} episodes\n\n"
            f"{table}\n\nTraining planes: "
            + ", ".join(f"throw {t}: {s['mean']:.4f} +- {s['std']:.4f}" for t, s in summary["train"].items())
            + "\n"
        )
        report.plot_learning_curves(self.run_dir)
        return summary


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m ppt.train", description=__doc__.splitlines()[0], epilog=keys_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    p.add_argument("overrides", nargs="*", help="config overrides key=value, anywhere on the line (keys below)")
    p.add_argument("--setting", choices=SETTINGS, default="multistep", help="or setting=...; sizes follow the last")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto", help="auto: fast with a GPU, cpu without")
    p.add_argument("--run-dir", type=Path, help="where the run folder goes (default runs/<setting>-<time>)")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue the run in RUN_DIR")
    p.add_argument(
        "--from-step", type=int, help="with --resume: the checkpoint step to restore (later ones are deleted)"
    )
    p.add_argument("--no-progress", action="store_true", help="a line per chunk instead of a progress bar")
    p.add_argument("--no-clip", action="store_true", help="no clip of the throws at the end (figures/throws.gif)")
    p.add_argument(
        "--no-best-launch", action="store_true", help="no search of the best launch on the unseen planes at the end"
    )
    return p


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = _parser().parse_args(options)
    args.overrides += overrides
    return args


def resolve(args: argparse.Namespace) -> tuple[TrainConfig, Path]:
    """The run's config and folder, validated; nothing is compiled yet."""
    if args.from_step is not None and not args.resume:
        raise ConfigError("--from-step picks the checkpoint to resume: it needs --resume RUN_DIR")
    if args.resume:
        if args.overrides:
            raise ConfigError("--resume continues a run with its own config; overrides are not allowed")
        config_path = args.resume / "config.json"
        if not config_path.exists():
            raise ConfigError(f"{args.resume} is not a run folder (no config.json)")
        config = read_config(config_path)
        if args.from_step is not None:
            check_step(args.resume, args.from_step)
        for name in LOGS:  # before anything is built or deleted
            read_log(args.resume / name)
        return config, args.resume
    config = configure(args.preset, args.setting, args.overrides)
    run_dir = args.run_dir or Path("runs") / f"{config.setting}-{time.strftime('%Y%m%d-%H%M%S')}"
    if (run_dir / "config.json").exists():
        raise ConfigError(f"{run_dir} already holds a run; resume it with --resume {run_dir}")
    return config, run_dir


def interrupted(run_dir: Path | None) -> str:
    """Where a run stopped by Ctrl-C stands, in one line."""
    if run_dir is None or not (run_dir / "config.json").exists():
        return "interrupted before the run folder was written; nothing to resume"
    done = checkpoints(run_dir)
    where = f"from step {done[-1][0]}" if done else "from step 0 (no checkpoint yet)"
    return f"interrupted; continue {where} with: {resume_command(run_dir)}"


def resume_command(run_dir: Path) -> str:
    """The command that resumes ``run_dir``, with the interpreter that runs this one (a bare
    ``python`` may be another, outside the virtual environment, without ppt's packages)."""
    python = Path(sys.executable)
    with contextlib.suppress(ValueError):
        if python.is_absolute() and len(python.relative_to(Path.cwd()).parts) > 1:  # .venv/bin/python
            python = python.relative_to(Path.cwd())
    return f"{shlex.quote(str(python))} -m ppt.train --resume {shlex.quote(str(run_dir))}"


def write_timing(run_dir: Path, clock: Clock, planes_seconds: float, total_seconds: float) -> None:
    """``timing.json``: this invocation's wall seconds per phase (the planes' models; compile, the
    estimator's bank simulated meanwhile, and ``bank``, the wait for it after; train, evaluate,
    checkpoint, best_launch, clip) and in all; ``timing.csv`` has each chunk's. A resumed run
    rewrites it with its own invocation's."""
    phases = {"planes": planes_seconds, **clock.seconds}
    report.write_json(run_dir / "timing.json", {**phases, "total": total_seconds})


def train(config: TrainConfig, run_dir: Path, args: argparse.Namespace) -> int:
    vae_state = load_vae(config)
    if not args.resume:
        start_folder(run_dir, config)
    print(f"run folder: {run_dir}  ({config.setting}, {config.throws} throws, {jax.default_backend()})", flush=True)
    started = time.perf_counter()
    fleets = build_fleets(config, progress=True)
    planes_seconds, clock = time.perf_counter() - started, Clock()

    def compiled(practice) -> tuple[Runner, TrainState | None, int, dict]:  # the bank's shapes only
        runner = Runner(config, run_dir, make_train(config, fleets[0], vae_state, practice), fleets, clock)
        state, step = runner.restore(args.from_step) if args.resume else (None, 0)
        if state is not None:
            print(f"resumed from step {step}", flush=True)
        return runner, state, step, runner.compile(state)

    practice, (runner, state, step, programs) = practice_beside(config, fleets[0], compiled, True, clock)
    state = runner.start(state, programs, TrainData(fleets[0], practice))
    state, rewards = runner.run(state, step, programs, resumed=bool(args.resume), progress=not args.no_progress)
    if rewards is None:  # a finished run resumed: its final evaluation again
        with stage("evaluating the finished run on the training and unseen planes"):
            rewards = runner.evaluate(programs, state)
    summary = runner.finish(rewards, best_launch=not args.no_best_launch)
    if not args.no_clip:
        with runner.clock.phase("clip"):
            render.clip_after_training(config, state, fleets[1], runner.eval_rng, run_dir)  # figures/throws.gif
    write_timing(run_dir, runner.clock, planes_seconds, time.perf_counter() - started)
    print((run_dir / "evaluation.md").read_text())
    last, throw = summary["unseen"][max(summary["unseen"])], max(summary["unseen"])
    beside = ""
    if "unseen_best_launch" in summary:
        beside = f", best launch's {-summary['unseen_best_launch'][throw]['mean']:.3f} m (same planes and targets)"
    print(f"unseen planes, throw {throw}: agent's mean miss {-last['mean']:.3f} m{beside}; run folder {run_dir}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    run_dir = None
    try:
        config, run_dir = resolve(args)
        return train(config, run_dir, args)
    except (ConfigError, checkpoint.CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a run folder's file that cannot be read or written: its name and why
        print(f"error: {err.filename}: {err.strerror}" if err.filename else f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{interrupted(run_dir)}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
