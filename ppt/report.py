"""Evaluation tables beside the paper's numbers, and the figures of a run folder."""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

# The paper's ("Learning to Accurately Throw Paper Planes") rewards on 20 unseen planes, mean and std.
PAPER_ONESTEP = {0: (-0.4913, 0.2461), 5: (-0.3676, 0.1827)}
PAPER_MULTISTEP = {
    1: (-2.1175, 1.2290), 2: (-1.9544, 0.8115), 3: (-2.0931, 0.8646),
    4: (-2.1432, 0.5443), 5: (-2.1525, 0.9796), 6: (-2.3030, 1.0560),
}  # fmt: skip


def replace_atomically(path: Path | str, write: Callable[[BinaryIO], object]) -> Path:
    """``write`` into a file beside ``path`` that is then renamed over it (its folder made first),
    so a run stopped mid-write keeps the previous file, or none; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    with open(partial, "wb") as f:
        write(f)
    os.replace(partial, path)
    return path


def write_json(path: Path | str, data) -> Path:
    """Write ``data`` to ``path`` as indented JSON (``replace_atomically``); returns the path."""
    return replace_atomically(path, lambda f: f.write(json.dumps(data, indent=2).encode()))


def summarize(rewards: np.ndarray) -> dict:
    """Per throw number (1-based): mean and std of rewards (episodes, throws) over episodes."""
    rewards = np.asarray(rewards, np.float64)
    return {
        t + 1: {"mean": float(rewards[:, t].mean()), "std": float(rewards[:, t].std())} for t in range(rewards.shape[1])
    }


def evaluation_table(setting: str, history: int, summary: dict, label: str = "ppt reward") -> str:
    """Markdown: evaluation rewards (``label``) next to the paper's for the same setting."""
    if setting == "onestep":
        last = summary[max(summary)]
        paper = PAPER_ONESTEP.get(history)
        paper_text = f"{paper[0]:.4f} +- {paper[1]:.4f}" if paper else "-"
        return "\n".join([
            f"| one-step, previous trajectories | {label} | paper reward |",
            "| --- | ---: | ---: |",
            f"| n = {history} | {last['mean']:.4f} +- {last['std']:.4f} | {paper_text} |",
        ])  # fmt: skip
    rows = [f"| multistep, throw number | {label} | paper reward |", "| ---: | ---: | ---: |"]
    for t, s in summary.items():
        paper = PAPER_MULTISTEP.get(t)
        paper_text = f"{paper[0]:.4f} +- {paper[1]:.4f}" if paper else "-"
        rows.append(f"| {t} | {s['mean']:.4f} +- {s['std']:.4f} | {paper_text} |")
    return "\n".join(rows)


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def finish_figure(fig, ax, path: Path, xlabel: str, ylabel: str, title: str = "") -> Path:
    """Label, grid, legend, save as PNG and close: every figure of a run ends the same way."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


REWARD_LABEL = "reward (minus miss distance, m)"


def _smooth(x: np.ndarray, window: int) -> np.ndarray:
    window = max(1, min(window, len(x)))
    return np.convolve(x, np.ones(window) / window, mode="valid")


def plot_learning_curves(run_dir: Path) -> list[Path]:
    """figures/learning_curve.png (paper Fig. 3a: training reward and evaluation on training and
    unseen planes) and, for multistep runs, figures/reward_per_throw.png (Fig. 3b)."""
    run_dir = Path(run_dir)
    metrics = read_csv(run_dir / "metrics.csv")
    evals = read_csv(run_dir / "eval.csv") if (run_dir / "eval.csv").exists() else {}
    out_dir = run_dir / "figures"
    out_dir.mkdir(exist_ok=True)
    written = []

    fig, ax = plt.subplots(figsize=(6, 4))
    if metrics:
        window = max(1, len(metrics["step"]) // 50)
        ax.plot(_smooth(metrics["throws"], window), _smooth(metrics["reward"], window), label="training throws", lw=1)
    if evals:
        last = evals["throw_number"] == evals["throw_number"].max()
        for split, style in (("train", "--o"), ("unseen", "-o")):
            sel = last & (evals["split"] == (0 if split == "train" else 1))
            ax.plot(evals["throws"][sel], evals["mean"][sel], style, ms=3, label=f"evaluation, {split} planes")
    written.append(finish_figure(fig, ax, out_dir / "learning_curve.png", "throws", REWARD_LABEL))

    if metrics and metrics["throw_number"].max() > 1:
        fig, ax = plt.subplots(figsize=(6, 4))
        numbers = metrics["throw_number"].astype(int)
        for t in range(1, numbers.max() + 1):
            sel = numbers == t
            window = max(1, sel.sum() // 30)
            ax.plot(
                _smooth(metrics["throws"][sel], window), _smooth(metrics["reward"][sel], window), label=f"throw {t}"
            )
        title = "reward per throw number over training"
        written.append(finish_figure(fig, ax, out_dir / "reward_per_throw.png", "throws", REWARD_LABEL, title))
    return written
