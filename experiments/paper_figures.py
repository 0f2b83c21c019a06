"""The paper's Figure 3 from sweep folders (``experiments/sweep.py`` outputs).

    python experiments/paper_figures.py --onestep0 DIR --onestep5 DIR --multistep DIR --out docs/figures

3a: one-step agents with n = 0 and n = 5 previous throws: evaluation reward over training on the
training and the unseen planes (mean over seeds, band: min to max). 3b: the multistep agent's
training reward per throw number of the episode (mean over seeds, smoothed).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ppt.host import SPLITS  # noqa: E402
from ppt.report import REWARD_LABEL, finish_figure, read_csv  # noqa: E402


def _seeds(sweep: Path, name: str) -> list[dict[str, np.ndarray]]:
    return [read_csv(d / name) for d in sorted(sweep.glob("seed_*"))]


def figure_3a(onestep: dict[int, Path], out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for (n, sweep), color in zip(sorted(onestep.items()), ("tab:blue", "tab:orange")):
        runs = _seeds(sweep, "eval.csv")
        for split, style in (("train", "--"), ("unseen", "-")):
            curves = []
            for e in runs:
                sel = (e["split"] == SPLITS[split]) & (e["throw_number"] == e["throw_number"].max())
                curves.append((e["throws"][sel], e["mean"][sel]))
            x, y = curves[0][0], np.stack([c[1] for c in curves])
            ax.plot(x, y.mean(0), style, color=color, marker="o", ms=3, label=f"n = {n}, {split} planes")
            ax.fill_between(x, y.min(0), y.max(0), color=color, alpha=0.15)
    title = "one-step: with and without previous throws"
    return finish_figure(fig, ax, out / "fig3a_onestep.png", "training throws", f"evaluation {REWARD_LABEL}", title)


def figure_3b(multistep: Path, out: Path) -> Path:
    runs = _seeds(multistep, "metrics.csv")
    fig, ax = plt.subplots(figsize=(6.5, 4))
    numbers = runs[0]["throw_number"].astype(int)
    for t in range(1, numbers.max() + 1):
        sel = numbers == t
        y = np.stack([m["reward"][sel] for m in runs]).mean(0)
        window = max(1, len(y) // 10)
        smooth = np.convolve(y, np.ones(window) / window, mode="valid")
        ax.plot(runs[0]["throws"][sel][window - 1 :], smooth, label=f"throw {t}")
    title = "multistep: reward per throw of the episode"
    return finish_figure(fig, ax, out / "fig3b_multistep.png", "training throws", f"training {REWARD_LABEL}", title)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--onestep0", type=Path, required=True)
    p.add_argument("--onestep5", type=Path, required=True)
    p.add_argument("--multistep", type=Path, required=True)
    p.add_argument("--out", type=Path, default=Path("docs/figures"))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for path in (figure_3a({0: args.onestep0, 5: args.onestep5}, args.out), figure_3b(args.multistep, args.out)):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
