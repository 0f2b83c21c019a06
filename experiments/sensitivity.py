"""Sensitivity study (the paper's appendix A.3): how much each design parameter moves a throw.

    python experiments/sensitivity.py [--levels 100] [--out DIR | --docs]

Writes sensitivity.png and sensitivity.json to a run folder (default runs/sensitivity-<time>);
``--docs`` writes the committed docs/figures/sensitivity.png and docs/sensitivity.json instead.

Per parameter (M x, M y, C x, C y, C z, B x, B y, B z), ``levels`` designs that move only that
coordinate of the vertex and its mirror image (x mirrored, y and z equal, so the plane stays
symmetric) across its ``DesignRanges`` interval; each flies the report's reference throw (from
(0, 0, 3 m) at (0, 10, 0) m/s, rotated 40 degrees about x). The score is the sum of squared
differences (SSD) of the positions against the base design's trajectory, point by point.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ppt.sim.model import PhysicsConfig, build_fleet  # noqa: E402
from ppt.sim.plane import DesignRanges, PlaneDesign, base_design, project_mass_points, vertex_index  # noqa: E402
from ppt.sim.rotation import axis_angle  # noqa: E402
from ppt.sim.throw import FlightConfig, Launch, throw  # noqa: E402
from ppt.versions import versions  # noqa: E402

PARAMETERS = [("M", 0), ("M", 1), ("C", 0), ("C", 1), ("C", 2), ("B", 0), ("B", 1), ("B", 2)]


def sweep_designs(levels: int, ranges: DesignRanges) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (P * levels + 1, 10, 3), the base design last, and the values (P, levels)."""
    base = np.asarray(base_design().vertices, np.float64)
    lo, hi = ranges.bounds()
    designs, values = [], []
    for name, axis in PARAMETERS:
        i, mirror = vertex_index(name), vertex_index(name + "'")
        grid = np.linspace(lo[i, axis], hi[i, axis], levels)
        values.append(grid)
        for v in grid:
            d = base.copy()
            d[i, axis] = v
            d[mirror, axis] = -v if axis == 0 else v
            designs.append(d)
    designs.append(base)
    return np.asarray(project_mass_points(jnp.asarray(np.stack(designs)))), np.stack(values)


def reference_launch(count: int) -> Launch:
    quat = axis_angle(jnp.array([1.0, 0.0, 0.0]), jnp.deg2rad(40.0))
    return Launch(
        position=jnp.tile(jnp.array([0.0, 0.0, 3.0]), (count, 1)),
        quat=jnp.tile(quat, (count, 1)),
        velocity=jnp.tile(jnp.array([0.0, 10.0, 0.0]), (count, 1)),
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--levels", type=int, default=100)
    p.add_argument("--out", type=Path, help="run folder (default runs/sensitivity-<time>)")
    p.add_argument("--docs", action="store_true", help="write docs/figures/sensitivity.png and docs/sensitivity.json")
    args = p.parse_args(argv)
    if args.docs:
        figure, summary_path = Path("docs/figures/sensitivity.png"), Path("docs/sensitivity.json")
    else:
        out = args.out or Path(f"runs/sensitivity-{datetime.datetime.now():%Y%m%d-%H%M%S}")
        figure, summary_path = out / "sensitivity.png", out / "sensitivity.json"
    started = time.perf_counter()
    vertices, values = sweep_designs(args.levels, DesignRanges())
    fleet = build_fleet(PlaneDesign(vertices=jnp.asarray(vertices, jnp.float32)), PhysicsConfig())
    count = fleet.num_designs
    flight = jax.jit(throw, static_argnums=3)(
        fleet, reference_launch(count), jnp.zeros(3), FlightConfig(record_points=128)
    )
    positions = np.asarray(flight.trajectory[..., :3], np.float64)
    ssd = ((positions[:-1] - positions[-1]) ** 2).sum(axis=(1, 2)).reshape(len(PARAMETERS), args.levels)
    seconds = time.perf_counter() - started

    fig, axes = plt.subplots(2, 4, figsize=(14, 6), sharey=True)
    for ax, (name, axis), v, s in zip(axes.flat, PARAMETERS, values, ssd):
        ax.plot(v * 1000, s)
        ax.axvline(np.asarray(base_design().vertices)[vertex_index(name), axis] * 1000, color="grey", lw=0.8, ls="--")
        ax.set_title(f"{name} {'xyz'[axis]}")
        ax.set_xlabel("mm")
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("SSD vs base trajectory (m^2)")
    fig.suptitle("reference throw: trajectory change per design parameter (dashed: base design)")
    fig.tight_layout()
    for path in (figure, summary_path):
        path.parent.mkdir(parents=True, exist_ok=True)
    produced_by = versions()  # before anything is written, which would mark the tree dirty
    fig.savefig(figure, dpi=110)
    summary = {f"{n} {'xyz'[a]}": {"max_ssd": float(s.max()), "range_mm": [float(v[0] * 1000), float(v[-1] * 1000)]}
               for (n, a), v, s in zip(PARAMETERS, values, ssd)}  # fmt: skip
    summary_path.write_text(json.dumps({"levels": args.levels, "seconds": seconds, "device": str(jax.devices()[0]),
                                     "parameters": summary, "versions": produced_by}, indent=2))  # fmt: skip
    for k, v in sorted(summary.items(), key=lambda kv: -kv[1]["max_ssd"]):
        print(f"{k}: max SSD {v['max_ssd']:.3g} m^2 over {v['range_mm'][0]:.1f}..{v['range_mm'][1]:.1f} mm")
    print(f"{count} throws in {seconds:.1f} s; wrote {figure} and {summary_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
