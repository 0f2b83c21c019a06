"""Parameter-range search: which designs can reach the task's targets at all?

The paper trained an agent per design (130 designs) to find the designs that can be learned.
This asks the question the agent's success depends on directly: for each random design from the
default ranges, the best launch's miss (``ppt.oracle.best_launch``: grid, CEM, gradient steps,
scored like the reward) on targets drawn afresh for that design from the task's distribution.
That miss is achievable, an upper bound on the best one. It reports the miss against each design
parameter, the fraction of targets within 0.10 m, and the winglet-z range whose designs reach the
targets (median miss below ``--threshold``).

    python experiments/range_search.py [--designs 130] [--targets 64] [--search thorough] [--out runs/range-search] \
        [ranges.winglet_z=(0.04,0.08) task.bounds.speed=(3,16) ...]

Config overrides (``ppt.train``'s keys; ``ranges.*``, ``task.*`` and ``flight.*`` matter here)
widen the ranges searched, so the search can find where designs stop flying, or change the launch
bounds. The JSON holds a map of the fraction of targets within 0.10 m over bins
of wing-tip z (B) and winglet z (C), the two parameters the report names.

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

from ppt.config import override, split_overrides, to_dict  # noqa: E402
from ppt.learn import task  # noqa: E402
from ppt.learn.config import ConfigError, TrainConfig  # noqa: E402
from ppt.oracle import CHEAP, MEDIUM, THOROUGH, best_launch  # noqa: E402
from ppt.sim.model import build_fleet  # noqa: E402
from ppt.sim.plane import sample_designs, vertex_index  # noqa: E402
from ppt.versions import versions  # noqa: E402

SEARCHES = {"cheap": CHEAP, "medium": MEDIUM, "thorough": THOROUGH}
WITHIN = 0.10  # metres


def design_parameters(vertices: np.ndarray) -> dict[str, np.ndarray]:
    c, c2 = vertices[:, vertex_index("C"), 2], vertices[:, vertex_index("C'"), 2]
    b, b2 = vertices[:, vertex_index("B"), 2], vertices[:, vertex_index("B'"), 2]
    m, m2 = vertices[:, vertex_index("M"), 1], vertices[:, vertex_index("M'"), 1]
    return {
        "min C z": np.minimum(c, c2), "C z - C' z": c - c2, "B z (mean)": (b + b2) / 2, "M y (mean)": (m + m2) / 2,
        "C z (mean)": (c + c2) / 2,
        "C z - B z (mean)": (c + c2 - b - b2) / 2,  # how far the winglets stand above the wing tips
    }  # fmt: skip


def reach_map(wing_tip: np.ndarray, winglet: np.ndarray, miss: np.ndarray, bins: int = 6) -> dict:
    """The fraction of targets within 0.10 m over a ``bins`` x ``bins`` grid of (wing-tip z,
    winglet z), each (D,), pooling the targets of every design in a cell; miss (D, N)."""
    b_edges = np.linspace(wing_tip.min(), wing_tip.max() + 1e-9, bins + 1)
    c_edges = np.linspace(winglet.min(), winglet.max() + 1e-9, bins + 1)
    b_cell = np.clip(np.digitize(wing_tip, b_edges) - 1, 0, bins - 1)
    c_cell = np.clip(np.digitize(winglet, c_edges) - 1, 0, bins - 1)
    within = np.full((bins, bins), np.nan)
    count = np.zeros((bins, bins), int)
    for i in range(bins):
        for j in range(bins):
            sel = (b_cell == i) & (c_cell == j)
            count[i, j] = sel.sum()
            if sel.any():
                within[i, j] = float(np.mean(miss[sel] < WITHIN))
    return {"wing_tip_z_edges": b_edges.tolist(), "winglet_z_edges": c_edges.tolist(), "designs": count.tolist(),
            "within_0.10m": [[None if np.isnan(v) else v for v in row] for row in within]}  # fmt: skip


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
    p.add_argument("overrides", nargs="*", help="config overrides key=value (ranges.*, task.*, flight.*)")
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    try:
        config = override(TrainConfig(), args.overrides + overrides)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cpu = jax.default_backend() != "gpu" if args.cpu is None else args.cpu
    designs_count = args.designs or (16 if cpu else 130)
    targets = args.targets or (16 if cpu else 64)
    search_name = args.search or ("cheap" if cpu else "thorough")
    batches = -(-designs_count // args.batch)
    args.out.mkdir(parents=True, exist_ok=True)

    ranges, task_config = config.ranges, config.task
    flight = dataclasses.replace(config.flight, record_points=max(config.flight.record_points, 128))
    design_rng, task_rng, search_rng = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    designs = sample_designs(design_rng, batches * args.batch, ranges)
    every = build_fleet(designs)  # once: a fleet built anew would compile the search anew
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
    reach = reach_map(params["B z (mean)"], params["C z (mean)"], miss)
    result = {
        "designs": designs_count, "targets_per_design": targets, "search": search_name,
        "search_config": dataclasses.asdict(SEARCHES[search_name]), "seconds": seconds,
        "device": str(jax.devices()[0]), "median_best_launch_miss_all": float(np.median(median)),
        "fraction_within_0.10m": float(np.mean(miss < WITHIN)),
        "fraction_usable": float(np.mean(median < args.threshold)), "threshold": args.threshold,
        "winglet_bins": bins, "usable_winglet_z": [usable_low, ranges.winglet_z[1]] if usable_low else None,
        "spearman": {k: float(_spearman(v, median)) for k, v in params.items()}, "reach_map": reach,
        "ranges": to_dict(ranges), "bounds": to_dict(task_config.bounds), "versions": versions(),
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
    plot_reach_map(reach, args.out / "reach_map.png")
    print(
        json.dumps({k: v for k, v in result.items() if k not in ("versions", "winglet_bins", "per_design")}, indent=2)
    )
    for b in bins:
        print(b)
    return 0


def plot_reach_map(reach: dict, path: Path) -> None:
    within = np.array([[np.nan if v is None else v for v in row] for row in reach["within_0.10m"]])
    b, c = np.asarray(reach["wing_tip_z_edges"]) * 1000, np.asarray(reach["winglet_z_edges"]) * 1000
    fig, ax = plt.subplots(figsize=(5, 4))
    mesh = ax.pcolormesh(b, c, within.T, vmin=0, vmax=1, cmap="viridis")
    fig.colorbar(mesh, label=f"targets within {WITHIN:.2f} m")
    ax.plot(b, b, color="w", lw=0.8, ls="--", label="winglet level with wing tip")
    ax.set(xlabel="wing-tip z, B (mm)", ylabel="winglet z, C (mm)", xlim=(b[0], b[-1]), ylim=(c[0], c[-1]))
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


if __name__ == "__main__":
    raise SystemExit(main())
