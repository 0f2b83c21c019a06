"""Two sweeps' training seeds paired: each seed's final miss on the unseen planes (the last throw of
an episode, from the seed's ``eval.csv``), the per-seed difference and its 95% t-interval.

The sweeps' folders are those of ``experiments/sweep.py`` (or ``experiments/results.py --out``):
one ``seed_<k>`` folder per training seed. Seeds are paired by name, so both sweeps must have
trained the same seeds; the unseen planes are those of the configs' ``eval_seed``.

    python experiments/paired.py docs/results/gpu_h200/sweeps/onestep_n5 docs/results/gpu_h200/sweeps/onestep_n0 \
        --json docs/results/gpu_h200/paired_n5_n0.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tuning import t_interval

UNSEEN = 1  # eval.csv's split column: 0 the training planes, 1 the unseen planes


def final_unseen_miss(run: Path) -> float:
    """The mean miss (m) of the last evaluation's last throw on the unseen planes of one run."""
    rows = np.genfromtxt(run / "eval.csv", delimiter=",", names=True)
    rows = rows[rows["split"] == UNSEEN]
    if rows.size == 0:
        raise ValueError(f"{run / 'eval.csv'} has no evaluation on the unseen planes")
    rows = rows[rows["step"] == rows["step"].max()]
    return float(-rows["mean"][rows["throw_number"] == rows["throw_number"].max()][0])


def seed_misses(sweep: Path) -> dict[str, float]:
    runs = sorted(p for p in sweep.glob("seed_*") if (p / "eval.csv").is_file())
    if not runs:
        raise ValueError(f"{sweep} holds no seed_*/eval.csv")
    return {p.name: final_unseen_miss(p) for p in runs}


def paired(a: Path, b: Path) -> dict:
    """Per seed the misses of sweeps ``a`` and ``b``, and ``a - b`` with its mean's 95% t-interval."""
    ma, mb = seed_misses(a), seed_misses(b)
    if set(ma) != set(mb):
        raise ValueError(f"the sweeps trained different seeds: {sorted(ma)} against {sorted(mb)}")
    seeds = sorted(ma, key=lambda s: int(s.split("_")[1]))
    diff = np.array([ma[s] - mb[s] for s in seeds])
    mean, low, high = t_interval(diff)
    reference = float(np.mean([mb[s] for s in seeds]))
    return {
        "a": str(a), "b": str(b), "seeds": seeds,
        "a_miss": [ma[s] for s in seeds], "b_miss": [mb[s] for s in seeds],
        "difference": diff.tolist(), "difference_mean": mean, "difference_95": [low, high],
        "relative_change": mean / reference,
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", type=Path, help="a sweep folder (seed_<k>/eval.csv)")
    p.add_argument("b", type=Path, help="the sweep it is compared with, same seeds")
    p.add_argument("--json", type=Path, help="write the result here")
    args = p.parse_args(argv)
    try:
        result = paired(args.a, args.b)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    low, high = result["difference_95"]
    print(
        f"{args.a} - {args.b}, seeds paired ({len(result['seeds'])}): {result['difference_mean']:+.3f} m "
        f"(95% interval {low:+.3f} to {high:+.3f}; {100 * result['relative_change']:+.0f}%)"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
