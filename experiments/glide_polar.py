"""The base dart's glide polar, trim, steady glide and range, beside a flat plate's.

    python experiments/glide_polar.py [--json PATH] [--out DIR] [physics overrides: blunt_drag=0.01 ...]

Polar: the fluid model's force on the dart held at a fixed attitude in a steady airflow (no spin),
decomposed relative to the airflow: drag along it, lift across it in the plane of symmetry, and the
pitching moment about the centre of mass. The angle of attack is the nose's (+y) pitch above the
airflow; the wings lie along y. Trim is where the pitching moment crosses zero with a restoring slope.

Steady glide ratio: from a long simulated flight (launched level from 200 m, ``--glide-time`` s),
horizontal distance over height lost during its last ``--window`` s, once the launch transient has
died out; the polar's L/D at trim is printed beside it (they agree when the glide is steady).
Range: horizontal distance of level launches from 3 m over launch speeds.

Reference figures: thin flat plates of aspect ratio 0.5 to 3 at chord Reynolds numbers 6e4 to 2e5
reach L/D max of about 5 to 7 (Pelletier and Mueller, J. Aircraft 37(5), 2000); folded paper darts
glide at about 4 to 6.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ppt.config import to_dict
from ppt.oracle import action_grid
from ppt.report import write_json
from ppt.sim.fluid import fluid_qfrc
from ppt.sim.model import Fleet, PhysicsConfig, build_fleet
from ppt.sim.plane import DesignRanges, PlaneDesign, base_design, sample_designs
from ppt.sim.rotation import axis_angle
from ppt.sim.throw import ActionBounds, FlightConfig, launch_from_action, throw, upright
from ppt.versions import versions

FLAT_PLATE_LD_MAX = (5.0, 7.0)  # Pelletier and Mueller 2000, AR 0.5 to 3, Re 6e4 to 2e5
PAPER_DART_GLIDE = (4.0, 6.0)
GLIDE_HEIGHT = 200.0  # m: high enough that the long flight never lands


def attitude_states(alpha_deg: jax.Array, speed: float) -> tuple[jax.Array, jax.Array]:
    """qpos (A, 7), qvel (A, 6): the dart at the origin pitched ``alpha`` above an airflow from +y."""
    alpha = jnp.deg2rad(jnp.asarray(alpha_deg))
    x_axis = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], alpha.dtype), (*alpha.shape, 3))
    qpos = jnp.concatenate([jnp.zeros((*alpha.shape, 3), alpha.dtype), axis_angle(x_axis, alpha)], axis=-1)
    qvel = jnp.zeros((*alpha.shape, 6), alpha.dtype).at[..., 1].set(speed)
    return qpos, qvel


def polar(fleet: Fleet, alpha_deg: jax.Array, speed: float) -> dict[str, jax.Array]:
    """Lift, drag (N), pitching moment about the COM (N m, positive nose up), and the generalized
    force (A, 6) at angles of attack (A,) for a one-design ``fleet`` moving along +y at ``speed``."""
    qpos, qvel = attitude_states(alpha_deg, speed)
    worlds = fleet.take(jnp.zeros(qpos.shape[0], int))
    qfrc = jax.vmap(fluid_qfrc, in_axes=(worlds.in_axes(), 0, 0))(worlds, qpos, qvel)
    # Motion along +y: drag is the force along -y, lift along +z; the body-frame x torque pitches.
    return {"lift": qfrc[:, 2], "drag": -qfrc[:, 1], "moment": qfrc[:, 3], "qfrc": qfrc}


def trim_angle(alpha_deg: np.ndarray, moment: np.ndarray) -> float:
    """First angle where the pitching moment falls through zero (a stable trim), interpolated."""
    crossing = np.flatnonzero((moment[:-1] > 0) & (moment[1:] <= 0))
    if len(crossing) == 0:
        return float("nan")
    i = crossing[0]
    return float(alpha_deg[i] + moment[i] / (moment[i] - moment[i + 1]) * (alpha_deg[i + 1] - alpha_deg[i]))


def steady_glide(world: Fleet, glide_time: float = 30.0, window: float = 10.0, speed: float = 6.0) -> dict:
    """Glide ratio, speed and sink rate over the last ``window`` s of a level launch from 200 m."""
    config = FlightConfig(max_time=glide_time, record_points=int(round(glide_time / 0.1)) + 1)
    launch = launch_from_action(jnp.array([[0.0, 0.0, speed]]), jnp.array([0.0, 0.0, GLIDE_HEIGHT]))
    flight = jax.jit(throw, static_argnums=3)(world, launch, jnp.zeros(3), config)
    traj = np.asarray(flight.trajectory[0], np.float64)
    if bool(flight.landed[0]) or bool(flight.diverged[0]):
        return {"glide_ratio": float("nan"), "speed": float("nan"), "sink_rate": float("nan")}
    start = traj[-1 - int(round(window / (config.record_every(world.timestep) * world.timestep)))]
    run = np.linalg.norm(traj[-1, :2] - start[:2])
    drop = start[2] - traj[-1, 2]
    return {
        "glide_ratio": float(run / drop),
        "speed": float(np.hypot(run, drop) / window),
        "sink_rate": float(drop / window),
    }


def ranges_from(world: Fleet, speeds: np.ndarray, height: float = 3.0) -> np.ndarray:
    """Horizontal distance (m) of level launches from ``height`` at each speed (S,)."""
    actions = jnp.stack([jnp.zeros(len(speeds)), jnp.zeros(len(speeds)), jnp.asarray(speeds)], axis=-1)
    launch = launch_from_action(actions, jnp.array([0.0, 0.0, height]))
    flight = jax.jit(throw)(world.take(jnp.zeros(len(speeds), int)), launch, jnp.zeros(3))
    return np.linalg.norm(np.asarray(flight.landing_position[:, :2]), axis=1)


def upright_fractions(designs: PlaneDesign, physics: PhysicsConfig, grid: tuple[int, int, int], max_bank: float):
    """(D,) fraction of a launch grid over ``ActionBounds`` (from 3 m) that each design flies
    without banking past ``max_bank`` degrees."""
    fleet = build_fleet(designs, physics)
    actions = action_grid(ActionBounds(), grid)
    worlds = fleet.take(jnp.repeat(jnp.arange(fleet.num_designs), len(actions)))
    launch = launch_from_action(jnp.tile(actions, (fleet.num_designs, 1)), jnp.array([0.0, 0.0, 3.0]))
    flight = jax.jit(throw)(worlds, launch, jnp.zeros(3))
    return np.asarray(upright(flight, max_bank)).reshape(fleet.num_designs, -1).mean(axis=1)


def _physics(overrides: list[str]) -> PhysicsConfig:
    fields = {f.name: f.type for f in dataclasses.fields(PhysicsConfig)}
    values = {}
    for item in overrides:
        key, _, value = item.partition("=")
        if key not in fields or key in ("paper", "wind", "fluid_model", "integrator"):
            raise SystemExit(f"unknown or unsupported override {item!r}; floats of PhysicsConfig, or thickness=")
        values[key] = float(value)
    thickness = values.pop("thickness", None)
    physics = PhysicsConfig(**values)
    if thickness is not None:
        physics = dataclasses.replace(physics, paper=dataclasses.replace(physics.paper, thickness=thickness))
    return physics


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="PhysicsConfig floats as key=value, and thickness=METRES")
    p.add_argument("--json", type=Path, help="write steady_glide_ratio, trim_angle_deg, the ranges and the polar")
    p.add_argument("--out", type=Path, help="figure folder (default runs/glide-polar-<time>)")
    p.add_argument("--speed", type=float, default=5.0, help="airspeed of the polar, m/s")
    p.add_argument("--glide-time", type=float, default=30.0)
    p.add_argument("--window", type=float, default=10.0)
    p.add_argument("--designs", type=int, default=20, help="designs per range mode for the upright fraction")
    p.add_argument("--grid", type=int, nargs=3, default=(5, 5, 5), metavar=("PITCH", "YAW", "SPEED"))
    p.add_argument("--max-bank", type=float, default=60.0, help="degrees: a flight past it has rolled over")
    p.add_argument("--no-plot", action="store_true")
    args = p.parse_args(argv)
    physics = _physics(args.overrides)

    world = build_fleet(base_design(), physics)
    alpha = np.linspace(-10.0, 50.0, 241)
    forces = {
        k: np.asarray(v, np.float64) for k, v in jax.jit(polar, static_argnums=2)(world, alpha, args.speed).items()
    }
    ld = forces["lift"] / forces["drag"]
    trim = trim_angle(alpha, forces["moment"])
    ld_trim = float(np.interp(trim, alpha, ld))
    glide = steady_glide(world, args.glide_time, args.window)
    speeds = np.arange(3.0, 12.5, 1.0)
    reach = ranges_from(world, speeds)

    fractions = {"base": float(upright_fractions(base_design(), physics, tuple(args.grid), args.max_bank)[0])}
    for mode in ("folded", "independent") if args.designs else ():
        designs = sample_designs(jax.random.PRNGKey(0), args.designs, DesignRanges(mode=mode))
        fractions[mode] = upright_fractions(designs, physics, tuple(args.grid), args.max_bank).tolist()

    best = int(np.argmax(ld))
    print(f"physics: blunt {physics.blunt_drag}, slender {physics.slender_drag}, Kutta {physics.kutta_lift}, "
          f"thickness {physics.paper.thickness * 1000:g} mm")  # fmt: skip
    print(f"polar at {args.speed:g} m/s: L/D max {ld[best]:.2f} at {alpha[best]:.1f} deg (flat plates, AR 0.5-3, "
          f"Re 6e4-2e5: {FLAT_PLATE_LD_MAX[0]:g} to {FLAT_PLATE_LD_MAX[1]:g})")  # fmt: skip
    print(f"trim (zero pitching moment about the COM): {trim:.2f} deg, L/D there {ld_trim:.2f}")
    print(f"steady glide (simulated, last {args.window:g} s of {args.glide_time:g} s): ratio {glide['glide_ratio']:.2f} "
          f"at {glide['speed']:.2f} m/s, sink {glide['sink_rate']:.2f} m/s (paper darts: 4 to 6)")  # fmt: skip
    print("range from 3 m, level launch: " + ", ".join(f"{s:g} m/s {r:.1f} m" for s, r in zip(speeds, reach)))
    grid_size = int(np.prod(args.grid))
    print(
        f"upright (|bank| < {args.max_bank:g} deg all flight) over a {grid_size}-launch grid: base {fractions['base']:.0%}"
    )
    for mode, f in fractions.items():
        if mode != "base":
            print(f"  {len(f)} designs, ranges mode {mode}: mean {np.mean(f):.0%}, median {np.median(f):.0%}, "
                  f"designs with >= half upright {np.mean(np.asarray(f) >= 0.5):.0%}")  # fmt: skip

    if args.json:
        summary = {
            "steady_glide_ratio": glide["glide_ratio"],
            "steady_glide_speed": glide["speed"],
            "trim_angle_deg": trim,
            "ld_at_trim": ld_trim,
            "ld_max": float(ld[best]),
            "ld_max_alpha_deg": float(alpha[best]),
            "ranges_from_3m": {f"{s:g}": float(r) for s, r in zip(speeds, reach)},
            "upright_fraction": fractions,
            "upright_definition": {"max_bank_deg": args.max_bank, "grid": list(args.grid), "launch_height_m": 3.0},
            "physics": dataclasses.asdict(physics),
            "flat_plate_ld_max": FLAT_PLATE_LD_MAX,
            "ranges": to_dict(DesignRanges()),
            "versions": versions(),
        }
        write_json(args.json, summary)
        print(f"wrote {args.json}")
    if not args.no_plot:
        out = args.out or Path(f"runs/glide-polar-{datetime.datetime.now():%Y%m%d-%H%M%S}")
        _plot(out / "glide_polar.png", alpha, forces, ld, trim, speeds, reach, glide)
        print(f"wrote {out / 'glide_polar.png'}")
    return 0


def _plot(path: Path, alpha, forces, ld, trim, speeds, reach, glide) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    axes[0].plot(alpha, forces["lift"], label="lift")
    axes[0].plot(alpha, forces["drag"], label="drag")
    axes[0].set_ylabel("N")
    axes[1].plot(alpha, ld, label="base dart")
    axes[1].axhspan(*FLAT_PLATE_LD_MAX, color="grey", alpha=0.2, label="flat plates' L/D max")
    axes[1].axhspan(*PAPER_DART_GLIDE, color="tab:green", alpha=0.15, label="paper darts' glide")
    axes[1].set_ylabel("L/D")
    axes[1].set_ylim(-5, 1.05 * np.nanmax(ld))
    axes[2].plot(alpha, forces["moment"] * 1000)
    axes[2].axhline(0, color="grey", lw=0.8)
    axes[2].set_ylabel("pitching moment about the COM (mN m)")
    for ax in axes[:3]:
        ax.axvline(trim, color="k", ls="--", lw=0.8, label=f"trim {trim:.1f} deg" if ax is axes[0] else None)
        ax.set_xlabel("angle of attack (deg)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=8)
    axes[3].plot(speeds, reach, "o-")
    axes[3].set_xlabel("launch speed (m/s), level from 3 m")
    axes[3].set_ylabel("range (m)")
    axes[3].grid(alpha=0.3)
    fig.suptitle(f"base dart: steady glide ratio {glide['glide_ratio']:.2f} at {glide['speed']:.1f} m/s")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
