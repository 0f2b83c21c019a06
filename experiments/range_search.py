"""Parameter-range search: which designs can hit the task's targets at all?

The paper trained an agent per design (130 designs) to find the designs that can be learned.
This asks the question the agent's success depends on directly: for each random design from
the report's ranges, the best miss of a grid of launch actions (``ppt.oracle``) over random
targets. It reports that miss against each design parameter, and the winglet-z range whose
designs reach the targets (median best miss below ``--threshold``).

    python experiments/range_search.py [--designs 130] [--targets 64] [--out runs/range-search]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ppt import task  # noqa: E402
from ppt.model import PhysicsConfig, build_fleet  # noqa: E402
from ppt.oracle import action_grid, best_miss  # noqa: E402
from ppt.plane import DesignRanges, sample_designs, vertex_index  # noqa: E402
from ppt.throw import FlightConfig  # noqa: E402
from ppt.versions import versions  # noqa: E402


def design_parameters(vertices: np.ndarray) -> dict[str, np.ndarray]:
    c, c2 = vertices[:, vertex_index("C"), 2], vertices[:, vertex_index("C'"), 2]
    b, b2 = vertices[:, vertex_index("B"), 2], vertices[:, vertex_index("B'"), 2]
    m, m2 = vertices[:, vertex_index("M"), 1], vertices[:, vertex_index("M'"), 1]
    return {"min C z": np.minimum(c, c2), "C z - C' z": c - c2, "B z (mean)": (b + b2) / 2, "M y (mean)": (m + m2) / 2}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--designs", type=int, default=130)
    p.add_argument("--targets", type=int, default=64)
    p.add_argument("--grid", type=int, nargs=3, default=(14, 19, 13), metavar=("PITCH", "YAW", "SPEED"))
    p.add_argument("--threshold", type=float, default=0.3, help="median best miss (m) of a usable design")
    p.add_argument("--group", type=int, default=1, help="designs thrown per batch (16 suits a GPU)")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--out", type=Path, default=Path("runs/range-search"))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    ranges = DesignRanges()  # the report's ranges
    designs = sample_designs(jax.random.PRNGKey(args.seed), args.designs, ranges)
    started = time.perf_counter()
    fleet = build_fleet(designs, PhysicsConfig())
    task_config = task.TaskConfig()
    targets = task.sample_targets(jax.random.PRNGKey(args.seed + 1), args.targets, task_config)
    actions = action_grid(task_config.bounds, tuple(args.grid))
    launch = jnp.array([0.0, 0.0, task_config.launch_height[0]])
    miss = np.asarray(
        jax.jit(best_miss, static_argnums=(4, 5))(
            fleet, targets, launch, actions, FlightConfig(record_points=128), args.group
        )
    )
    seconds = time.perf_counter() - started
    median = np.median(miss, axis=1)
    params = design_parameters(np.asarray(designs.vertices))

    # The usable winglet range: the lowest min-C-z bin edge above which designs' median miss is low.
    cz = params["min C z"]
    edges = np.linspace(ranges.winglet_z[0], ranges.winglet_z[1], 11)
    bins = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (cz >= lo) & (cz < hi + 1e-12)
        bins.append({"low": lo, "high": hi, "designs": int(sel.sum()),
                     "median_best_miss": float(np.median(median[sel])) if sel.any() else None})  # fmt: skip
    usable_low = next((b["low"] for i, b in enumerate(bins)
                       if all(c["median_best_miss"] is not None and c["median_best_miss"] < args.threshold
                              for c in bins[i:])), None)  # fmt: skip
    result = {
        "designs": args.designs, "targets": args.targets, "grid": list(args.grid), "seconds": seconds,
        "device": str(jax.devices()[0]), "median_best_miss_all": float(np.median(median)),
        "fraction_usable": float(np.mean(median < args.threshold)), "threshold": args.threshold,
        "winglet_bins": bins, "usable_winglet_z": [usable_low, ranges.winglet_z[1]] if usable_low else None,
        "spearman": {k: float(_spearman(v, median)) for k, v in params.items()}, "versions": versions(),
    }  # fmt: skip
    (args.out / "range_search.json").write_text(json.dumps(result, indent=2))

    fig, axes = plt.subplots(1, len(params), figsize=(4 * len(params), 3.5), sharey=True)
    for ax, (name, values) in zip(axes, params.items()):
        ax.scatter(values * 1000, median, s=10)
        ax.set_xlabel(f"{name} (mm)")
        ax.axhline(args.threshold, color="grey", lw=0.8, ls="--")
    axes[0].set_ylabel("median best miss over targets (m)")
    fig.suptitle(f"{args.designs} designs from the report's ranges: what a grid of launches can reach")
    fig.tight_layout()
    fig.savefig(args.out / "range_search.png", dpi=110)
    print(json.dumps({k: v for k, v in result.items() if k not in ("versions", "winglet_bins")}, indent=2))
    for b in bins:
        print(b)
    return 0


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


if __name__ == "__main__":
    raise SystemExit(main())
