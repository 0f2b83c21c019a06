"""Parameter-range search: which designs can reach the task's targets at all?

The paper trained an agent per design (130 designs) to find the designs that can be learned.
This asks the question the agent's success depends on directly: for each random design from the
default ranges, the best launch's miss (``ppt.oracle.best_launch``: grid, CEM, gradient steps,
scored like the reward) on targets drawn afresh for that design from the task's distribution.
That miss is achievable, an upper bound on the best one. It reports the miss against each design
parameter, the fraction of targets within 0.10 m, and the winglet-z range whose designs reach the
targets (median miss below ``--threshold``).

    python experiments/range_search.py [--designs 130] [--targets 64] [--search thorough] [--out runs/range-search]

Without a GPU the default is a few minutes' search on two cores (``--cpu``: 16 designs, 16
targets each, the cheap search); a line per batch of designs goes to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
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
from ppt.oracle import CHEAP, THOROUGH, best_launch  # noqa: E402
from ppt.plane import DesignRanges, sample_designs, vertex_index  # noqa: E402
from ppt.throw import FlightConfig  # noqa: E402
from ppt.versions import versions  # noqa: E402

SEARCHES = {"cheap": CHEAP, "thorough": THOROUGH}
WITHIN = 0.10  # metres


def design_parameters(vertices: np.ndarray) -> dict[str, np.ndarray]:
    c, c2 = vertices[:, vertex_index("C"), 2], vertices[:, vertex_index("C'"), 2]
    b, b2 = vertices[:, vertex_index("B"), 2], vertices[:, vertex_index("B'"), 2]
    m, m2 = vertices[:, vertex_index("M"), 1], vertices[:, vertex_index("M'"), 1]
    return {
        "min C z": np.minimum(c, c2), "C z - C' z": c - c2, "B z (mean)": (b + b2) / 2, "M y (mean)": (m + m2) / 2,
        "C z - B z (mean)": (c + c2 - b - b2) / 2,  # how far the winglets stand above the wing tips
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cpu", action=argparse.BooleanOptionalAction, default=None,
                   help="the small CPU size (default: when JAX sees no GPU)")  # fmt: skip
    p.add_argument("--designs", type=int, help="default 130, 16 with --cpu")
    p.add_argument("--targets", type=int, help="targets per design, default 64, 16 with --cpu")
    p.add_argument("--search", choices=SEARCHES, help="default thorough, cheap with --cpu")
    p.add_argument("--batch", type=int, default=8, help="designs searched per batch (one line of progress each)")
    p.add_argument("--threshold", type=float, default=0.3, help="median miss (m) of a usable design")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--out", type=Path, default=Path("runs/range-search"))
    args = p.parse_args(argv)
    cpu = jax.default_backend() != "gpu" if args.cpu is None else args.cpu
    designs_count = args.designs or (16 if cpu else 130)
    targets = args.targets or (16 if cpu else 64)
    search_name = args.search or ("cheap" if cpu else "thorough")
    batches = -(-designs_count // args.batch)
    args.out.mkdir(parents=True, exist_ok=True)

    ranges, task_config, flight = DesignRanges(), task.TaskConfig(), FlightConfig(record_points=128)
    design_rng, task_rng, search_rng = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    designs = sample_designs(design_rng, batches * args.batch, ranges)
    every = build_fleet(designs, PhysicsConfig())  # once: a fleet built anew would compile the search anew
    search = jax.jit(best_launch, static_argnums=(4, 5, 6))
    design = jnp.repeat(jnp.arange(args.batch), targets)
    started, misses = time.perf_counter(), []
    for b in range(batches):
        keys = jax.random.split(jax.random.fold_in(task_rng, b), 3)
        pairs = args.batch * targets  # fresh launches and targets for every design
        launch = task.sample_launches(keys[0], pairs, task_config)
        target = task.sample_targets(keys[1], pairs, task_config)
        fleet = every.take(jnp.arange(b * args.batch, (b + 1) * args.batch))
        found = search(fleet, design, launch, target, task_config.bounds, flight, SEARCHES[search_name], keys[2])
        misses.append(np.asarray(found.miss).reshape(args.batch, targets))
        print(f"range search: {min((b + 1) * args.batch, designs_count)}/{designs_count} designs, "
              f"{time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)  # fmt: skip
    miss = np.concatenate(misses)[:designs_count]
    seconds = time.perf_counter() - started
    median = np.median(miss, axis=1)
    params = design_parameters(np.asarray(designs.vertices)[:designs_count])

    # The usable winglet range: the lowest min-C-z bin edge above which designs' median miss is low.
    cz = params["min C z"]
    edges = np.linspace(ranges.winglet_z[0], ranges.winglet_z[1], 11)
    bins = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (cz >= lo) & (cz < hi + 1e-12)
        bins.append({"low": lo, "high": hi, "designs": int(sel.sum()),
                     "median_best_launch_miss": float(np.median(median[sel])) if sel.any() else None})  # fmt: skip
    usable_low = next((b["low"] for i, b in enumerate(bins)
                       if all(c["median_best_launch_miss"] is not None and c["median_best_launch_miss"] < args.threshold
                              for c in bins[i:])), None)  # fmt: skip
    result = {
        "designs": designs_count, "targets_per_design": targets, "search": search_name,
        "search_config": dataclasses.asdict(SEARCHES[search_name]), "seconds": seconds,
        "device": str(jax.devices()[0]), "median_best_launch_miss_all": float(np.median(median)),
        "fraction_within_0.10m": float(np.mean(miss < WITHIN)),
        "fraction_usable": float(np.mean(median < args.threshold)), "threshold": args.threshold,
        "winglet_bins": bins, "usable_winglet_z": [usable_low, ranges.winglet_z[1]] if usable_low else None,
        "spearman": {k: float(_spearman(v, median)) for k, v in params.items()}, "versions": versions(),
        "per_design": {"median_best_launch_miss": median.tolist(), "within_0.10m": np.mean(miss < WITHIN, axis=1).tolist(),
                       **{k: np.asarray(v).tolist() for k, v in params.items()}},
    }  # fmt: skip
    (args.out / "range_search.json").write_text(json.dumps(result, indent=2))

    fig, axes = plt.subplots(1, len(params), figsize=(4 * len(params), 3.5), sharey=True)
    for ax, (name, values) in zip(axes, params.items()):
        ax.scatter(values * 1000, median, s=10)
        ax.set_xlabel(f"{name} (mm)")
        ax.axhline(args.threshold, color="grey", lw=0.8, ls="--")
    axes[0].set_ylabel("median best-launch miss over targets (m)")
    fig.suptitle(f"{designs_count} designs from the default ranges: the miss their best launch achieves")
    fig.tight_layout()
    fig.savefig(args.out / "range_search.png", dpi=110)
    print(
        json.dumps({k: v for k, v in result.items() if k not in ("versions", "winglet_bins", "per_design")}, indent=2)
    )
    for b in bins:
        print(b)
    return 0


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


if __name__ == "__main__":
    raise SystemExit(main())
