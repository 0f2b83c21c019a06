"""Train an agent: ``python -m ppt.train [--setting S] [--preset P] [key=value ...]``.

The host loop around ``ppt.learner``: it builds the fleets, runs jitted chunks of training
steps, and per chunk appends metrics (``metrics.csv``, TensorBoard), evaluates on the training
and the unseen planes every ``eval_every`` chunks (``eval.csv``), and checkpoints the whole train
state every ``checkpoint_every`` chunks (``checkpoints/step_*``, orbax). A run folder holds
``config.json`` (resolved), ``versions.json``, those files, ``figures/`` and, at the end,
``evaluation.md``/``evaluation.json``.

``--resume RUN_DIR`` restores the latest checkpoint (or ``--from-step``), drops the metric rows
written after it, and continues; on CPU the result is identical to an uninterrupted run. Wall
times go to ``timing.csv`` so that ``metrics.csv`` stays exactly reproducible.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np

from ppt import checkpoint, report
from ppt import vae as vae_lib
from ppt.config import PRESETS, SETTINGS, ConfigError, TrainConfig, from_dict, override, preset, to_dict
from ppt.learner import Trainer, TrainState, make_train
from ppt.model import Fleet, build_fleet
from ppt.oracle import usable_designs
from ppt.plane import PlaneDesign, sample_designs
from ppt.versions import versions

CHECKPOINT = re.compile(r"^step_(\d+)$")
SPLITS = {"train": 0, "unseen": 1}


def default_preset() -> str:
    """``fast`` where JAX sees a GPU, ``cpu`` otherwise."""
    return "fast" if jax.default_backend() == "gpu" else "cpu"


def sample_plane_sets(config: TrainConfig) -> tuple[PlaneDesign, PlaneDesign, dict]:
    """The training designs (``design_seed``) and the unseen ones (``eval_seed``), same ranges,
    both through the same reachability filter when ``design_filter`` > 0."""
    sets, info = [], {}
    for name, seed, count in (
        ("train", config.design_seed, config.designs),
        ("unseen", config.eval_seed, config.eval_designs),
    ):
        rng = jax.random.PRNGKey(seed)
        if config.design_filter > 0:
            designs, seen = usable_designs(
                rng, count, config.ranges, config.physics, config.task, config.design_filter, config.filter_grid
            )
            info[name] = {k: v for k, v in seen.items() if k != "median_best_miss"}
        else:
            designs = sample_designs(rng, count, config.ranges)
        sets.append(designs)
    return sets[0], sets[1], info


def build_fleets(config: TrainConfig) -> tuple[Fleet, Fleet]:
    train, unseen, _ = sample_plane_sets(config)
    return build_fleet(train, config.physics), build_fleet(unseen, config.physics)


def load_vae(config: TrainConfig) -> vae_lib.VAEState | None:
    """The pretrained VAE named by the config, or None; a missing or mismatched one is an error."""
    if not config.vae_checkpoint:
        return None
    points = config.flight.record_points
    dummy = np.zeros((1, points, config.vae.features), np.float32)
    like = vae_lib.init(jax.random.PRNGKey(0), dummy, np.ones((1, points), bool), config.vae)
    return checkpoint.load(config.vae_checkpoint, like)


def checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(step, path) of the finished checkpoints, oldest first (orbax's temporary folders skipped)."""
    folder = Path(run_dir) / "checkpoints"
    found = [(int(m.group(1)), p) for p in folder.glob("step_*") if (m := CHECKPOINT.match(p.name))]
    return sorted(found)


def _truncate_csv(path: Path, last_step: int) -> None:
    """Keep the header and the rows of steps <= last_step (rows written after a checkpoint)."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    step = rows[0].index("step")
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows([rows[0], *(r for r in rows[1:] if int(r[step]) <= last_step)])


class CSVLog:
    """Appends rows to a CSV file, writing the header once."""

    def __init__(self, path: Path):
        self.path = path

    def write(self, rows: list[dict]) -> None:
        if not rows:
            return
        new = not self.path.exists() or self.path.stat().st_size == 0
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            if new:
                writer.writeheader()
            writer.writerows(rows)


def metric_rows(metrics: dict, first_step: int, envs: int) -> list[dict]:
    host = {k: np.asarray(v) for k, v in metrics.items()}
    count = len(next(iter(host.values())))
    rows = []
    for i in range(count):
        step = first_step + i + 1
        row = {"step": step, "throws": step * envs}
        row.update({k: repr(float(v[i])) if v.dtype.kind == "f" else int(v[i]) for k, v in sorted(host.items())})
        rows.append(row)
    return rows


def write_scalars(writer, rows: list[dict]) -> None:
    """Metric rows to TensorBoard, by throws; NaN (no update yet) is left out."""
    for row in rows:
        for key, value in row.items():
            if key not in ("step", "throws") and np.isfinite(float(value)):
                writer.add_scalar(f"train/{key}", float(value), row["throws"])


def eval_rows(rewards: dict[str, np.ndarray], step: int, envs: int) -> list[dict]:
    rows = []
    for split, r in rewards.items():
        for t, s in report.summarize(r).items():
            rows.append({
                "step": step, "throws": step * envs, "split": SPLITS[split], "throw_number": t,
                "mean": repr(s["mean"]), "std": repr(s["std"]),
            })  # fmt: skip
    return rows


class Runner:
    """One run folder and the jitted programs that advance it."""

    def __init__(self, config: TrainConfig, run_dir: Path, trainer: Trainer, fleets: tuple[Fleet, Fleet]):
        self.config, self.run_dir, self.trainer = config, Path(run_dir), trainer
        self.train_fleet, self.unseen_fleet = fleets
        self.chunk = jax.jit(trainer.chunk, donate_argnums=0)
        self.evaluate = jax.jit(trainer.evaluate)
        self.eval_rng = jax.random.PRNGKey(config.eval_seed)
        self.metrics = CSVLog(self.run_dir / "metrics.csv")
        self.evals = CSVLog(self.run_dir / "eval.csv")
        self.timing = CSVLog(self.run_dir / "timing.csv")

    def abstract_state(self):
        return jax.eval_shape(self.trainer.init, jax.random.PRNGKey(0))

    def evaluate_all(self, state: TrainState) -> dict[str, np.ndarray]:
        return {
            "train": np.asarray(self.evaluate(state, self.train_fleet, self.eval_rng)),
            "unseen": np.asarray(self.evaluate(state, self.unseen_fleet, self.eval_rng)),
        }

    def save(self, state: TrainState, step: int) -> None:
        folder = self.run_dir / "checkpoints"
        folder.mkdir(exist_ok=True)
        checkpoint.save(folder / f"step_{step:08d}", state)
        for _, old in checkpoints(self.run_dir)[: -self.config.keep_checkpoints]:
            shutil.rmtree(old)

    def restore(self, from_step: int | None = None) -> tuple[TrainState, int]:
        found = checkpoints(self.run_dir)
        if not found:
            raise ConfigError(f"no checkpoint in {self.run_dir / 'checkpoints'}: nothing to resume")
        if from_step is not None:
            found = [c for c in found if c[0] == from_step]
            if not found:
                raise ConfigError(f"no checkpoint of step {from_step} in {self.run_dir / 'checkpoints'}")
        step, path = found[-1]
        try:
            state = checkpoint.load(path, self.abstract_state())
        except ValueError as err:
            earlier = [s for s, _ in checkpoints(self.run_dir) if s < step]
            hint = f"; earlier checkpoints: steps {earlier}, resume one with --from-step" if earlier else ""
            raise ConfigError(f"{str(err).splitlines()[0][:300]}{hint}") from err
        for later, stale in checkpoints(self.run_dir):
            if later > step:  # the resumed run rewrites them (a corrupt one among them)
                print(f"removing checkpoint {stale.name}, after the restored step {step}", flush=True)
                shutil.rmtree(stale)
        _truncate_csv(self.run_dir / "metrics.csv", step)
        _truncate_csv(self.run_dir / "eval.csv", step)
        return state, step

    def run(self, state: TrainState, start_step: int, progress: bool = True) -> TrainState:
        from tensorboardX import SummaryWriter
        from tqdm import tqdm

        c = self.config
        writer = SummaryWriter(str(self.run_dir / "tensorboard"))
        bar = tqdm(total=c.throws, initial=start_step * c.envs, unit="throw", disable=not progress, dynamic_ncols=True)
        step = start_step
        try:
            for index in range(start_step // c.log_every, c.chunks):
                started = time.perf_counter()
                state, metrics = self.chunk(state)
                rows = metric_rows(metrics, step, c.envs)
                elapsed = time.perf_counter() - started
                step += c.log_every
                self.metrics.write(rows)
                self.timing.write(
                    [{"step": step, "seconds": repr(elapsed), "throws_per_s": repr(c.log_every * c.envs / elapsed)}]
                )
                write_scalars(writer, rows)
                last = index + 1 == c.chunks
                if (index + 1) % c.eval_every == 0 or last:
                    rewards = self.evaluate_all(state)
                    self.evals.write(eval_rows(rewards, step, c.envs))
                    for split, r in rewards.items():
                        writer.add_scalar(f"eval/{split}_reward", float(r[:, -1].mean()), step * c.envs)
                if (index + 1) % c.checkpoint_every == 0 or last:
                    self.save(state, step)
                miss = np.nanmean([float(r["miss"]) for r in rows])
                bar.set_postfix({"miss_m": f"{miss:.2f}", "throws/s": f"{c.log_every * c.envs / elapsed:.0f}"})
                bar.update(c.log_every * c.envs)
        finally:
            bar.close()
            writer.close()
        return state

    def finish(self, state: TrainState) -> dict:
        """Final evaluation tables and figures."""
        rewards = self.evaluate_all(state)
        summary = {split: report.summarize(r) for split, r in rewards.items()}
        table = report.evaluation_table(self.config.setting, self.config.history, summary["unseen"])
        (self.run_dir / "evaluation.json").write_text(json.dumps(summary, indent=2))
        (self.run_dir / "evaluation.md").write_text(
            f"# Evaluation on {self.config.eval_designs} unseen planes, {self.config.eval_episodes} episodes\n\n"
            f"{table}\n\nTraining planes: "
            + ", ".join(f"throw {t}: {s['mean']:.4f} +- {s['std']:.4f}" for t, s in summary["train"].items())
            + "\n"
        )
        report.plot_learning_curves(self.run_dir)
        return summary


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ppt.train", description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value (dotted keys: sac.learning_rate=1e-3)")
    p.add_argument("--setting", choices=SETTINGS, default="multistep")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto", help="auto: fast with a GPU, cpu without")
    p.add_argument("--run-dir", type=Path, help="where the run folder goes (default runs/<setting>-<time>)")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue the run in RUN_DIR")
    p.add_argument("--from-step", type=int, help="with --resume: the checkpoint step to restore")
    p.add_argument("--no-progress", action="store_true")
    return p


def resolve(args: argparse.Namespace) -> tuple[TrainConfig, Path]:
    """The run's config and folder, validated; nothing is compiled yet."""
    if args.resume:
        if args.overrides:
            raise ConfigError("--resume continues a run with its own config; overrides are not allowed")
        config_path = args.resume / "config.json"
        if not config_path.exists():
            raise ConfigError(f"{args.resume} is not a run folder (no config.json)")
        return from_dict(json.loads(config_path.read_text())), args.resume
    config = override(preset(default_preset() if args.preset == "auto" else args.preset, args.setting), args.overrides)
    run_dir = args.run_dir or Path("runs") / f"{config.setting}-{time.strftime('%Y%m%d-%H%M%S')}"
    if (run_dir / "config.json").exists():
        raise ConfigError(f"{run_dir} already holds a run; resume it with --resume {run_dir}")
    return config, run_dir


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_intermixed_args(argv)
    try:
        config, run_dir = resolve(args)
        vae_state = load_vae(config)
    except (ConfigError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    run_dir.mkdir(parents=True, exist_ok=True)
    if not args.resume:
        (run_dir / "config.json").write_text(json.dumps(to_dict(config), indent=2))
        (run_dir / "versions.json").write_text(json.dumps(versions(), indent=2))
    print(f"run folder: {run_dir}  ({config.setting}, {config.throws} throws, {jax.default_backend()})", flush=True)
    fleets = build_fleets(config)
    runner = Runner(config, run_dir, make_train(config, fleets[0], vae_state), fleets)
    try:
        if args.resume:
            state, step = runner.restore(args.from_step)
            print(f"resumed from step {step}", flush=True)
        else:
            state, step = jax.jit(runner.trainer.init)(jax.random.PRNGKey(config.seed)), 0
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        state = runner.run(state, step, progress=not args.no_progress)
    except KeyboardInterrupt:
        done = checkpoints(run_dir)
        where = f"step {done[-1][0]}" if done else "the start (no checkpoint yet)"
        print(f"\ninterrupted; continue from {where} with: python -m ppt.train --resume {run_dir}", file=sys.stderr)
        return 130
    summary = runner.finish(state)
    print((run_dir / "evaluation.md").read_text())
    last = summary["unseen"][max(summary["unseen"])]
    print(f"unseen planes, last throw: mean miss {-last['mean']:.3f} m; run folder {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
