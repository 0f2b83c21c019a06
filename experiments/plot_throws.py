"""3D trajectories of random designs and of the report's reference throw, with and without lift.

Writes throws.png to a run folder (default runs/throws-<time>; ``--docs``: the committed
docs/figures/throws.png) and prints the reference throw's glide distance with MuJoCo's ellipsoid
model (lift) and with its inertia-box model (drag only). ``--clip`` films the reference throw
(ppt.render: a .gif, or an .mp4 with imageio-ffmpeg) and ``--frame`` saves one still of it as a PNG.

    python experiments/plot_throws.py [--designs 8] [--seed 0] [--mode folded] [--out DIR | --docs]
        [--clip PATH] [--frame PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ppt import render  # noqa: E402
from ppt.sim.model import PhysicsConfig, build_fleet  # noqa: E402
from ppt.sim.plane import RANGE_MODES, DesignRanges, base_design, sample_designs, vertex_index  # noqa: E402
from ppt.sim.rotation import axis_angle  # noqa: E402
from ppt.sim.throw import Flight, FlightConfig, Launch, launch_from_action, throw  # noqa: E402

REFERENCE = dict(position=(0.0, 0.0, 3.0), velocity=(0.0, 10.0, 0.0), pitch_deg=40.0)  # the report's


def reference_flight(physics: PhysicsConfig, designs=None) -> Flight:
    """The report's reference throw: from (0, 0, 3), 10 m/s along +y, nose pitched up 40 degrees."""
    designs = base_design() if designs is None else designs
    fleet = build_fleet(designs, physics)
    n = fleet.num_designs
    quat = axis_angle(jnp.array([1.0, 0.0, 0.0]), jnp.deg2rad(REFERENCE["pitch_deg"]))
    launch = Launch(
        position=jnp.tile(jnp.array(REFERENCE["position"]), (n, 1)),
        quat=jnp.tile(quat, (n, 1)),
        velocity=jnp.tile(jnp.array(REFERENCE["velocity"]), (n, 1)),
    )
    return jax.jit(throw)(fleet, launch, jnp.zeros(3))


def film_reference(physics: PhysicsConfig, flight: Flight, clip: Path | None, frame: Path | None) -> None:
    """The reference throw (base design, ``reference_flight``) filmed, its landing point marked:
    a clip and one still, 30% of the way through the flight (the climb and the stall traced)."""
    caption = "reference throw, base design (red: where it lands)"
    shot = render.flight_shot(flight, 0, 0, flight.landing_position[0], FlightConfig(), physics.timestep, caption)
    config = render.ClipConfig(width=640, height=480)
    frames = render.film([shot], build_fleet(base_design(), physics), config)
    if clip is not None:
        print(f"wrote {render.write_clip(frames, clip, config.fps)}")
    if frame is not None:
        from PIL import Image

        frame.parent.mkdir(parents=True, exist_ok=True)
        flying = len(frames) - round(config.hold * config.fps)
        Image.fromarray(frames[int(0.3 * flying)]).save(frame)
        print(f"wrote {frame}")


def _draw(ax, flight: Flight, colors, labels) -> None:
    for traj, mask, color, label in zip(np.asarray(flight.trajectory), np.asarray(flight.mask), colors, labels):
        p = traj[mask, :3]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color, label=label, lw=1.5)
        ax.scatter(*p[-1], color=color, s=12)


def _lateral_limits(ax, *flights: Flight, least: float = 2.0) -> None:
    """x limits of at least +-``least`` m: left alone, matplotlib stretches a symmetric dart's
    float32 drift of 1e-5 m over the whole x axis."""
    x = np.concatenate([np.asarray(f.trajectory)[..., 0][np.asarray(f.mask)] for f in flights])
    half = max(least, float(np.abs(x).max()) * 1.05)
    ax.set_xlim(-half, half)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--designs", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mode", choices=RANGE_MODES, default=DesignRanges().mode, help="how designs are drawn")
    parser.add_argument("--out", type=Path, help="run folder (default runs/throws-<time>)")
    parser.add_argument("--docs", action="store_true", help="write docs/figures/throws.png")
    parser.add_argument(
        "--clip", type=Path, help="film the reference throw into this .gif or .mp4 (needs EGL or OSMesa)"
    )
    parser.add_argument("--frame", type=Path, help="save one frame of that film as this PNG")
    args = parser.parse_args(argv)
    out = (
        Path("docs/figures") if args.docs else args.out or Path(f"runs/throws-{datetime.datetime.now():%Y%m%d-%H%M%S}")
    )

    lift = PhysicsConfig()
    drag_only = dataclasses.replace(lift, fluid_model="inertia_box")
    with_lift, without_lift = reference_flight(lift), reference_flight(drag_only)
    reach = [float(np.linalg.norm(np.asarray(f.landing_position[0, :2]))) for f in (with_lift, without_lift)]
    print(f"reference throw, base design: {reach[0]:.2f} m with lift (ellipsoid model), "
          f"{reach[1]:.2f} m drag only (inertia box)")  # fmt: skip

    designs = sample_designs(jax.random.PRNGKey(args.seed), args.designs, DesignRanges(mode=args.mode))
    fleet = build_fleet(designs, lift)
    actions = jnp.tile(jnp.array([0.0, 0.0, 8.0]), (args.designs, 1))
    random_flights = jax.jit(throw)(fleet, launch_from_action(actions, jnp.array([0.0, 0.0, 3.0])), jnp.zeros(3))
    winglet = np.asarray(designs.vertices[:, [vertex_index("C"), vertex_index("C'")], 2]).mean(axis=1)

    fig = plt.figure(figsize=(13, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    _draw(ax, with_lift, ["tab:blue"], [f"ellipsoid model (lift): {reach[0]:.1f} m"])
    _draw(ax, without_lift, ["tab:red"], [f"inertia box (drag only): {reach[1]:.1f} m"])
    ax.set_title("Reference throw, base design\n(0, 0, 3) m, 10 m/s along +y, pitched 40 deg")
    ax.legend(loc="upper left", fontsize=8)
    _lateral_limits(ax, with_lift, without_lift)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    cmap = plt.get_cmap("viridis")
    span = np.ptp(winglet) or 1.0
    colors = [cmap((w - winglet.min()) / span) for w in winglet]
    _draw(ax2, random_flights, colors, [f"winglet z {w * 1000:.1f} mm" for w in winglet])
    ax2.set_title(
        f"{args.designs} random designs ({args.mode} ranges), 8 m/s level launch\n"
        "(colour: mean winglet tip height C/C' z)"
    )
    ax2.legend(loc="upper left", fontsize=7)
    _lateral_limits(ax2, random_flights)
    for a in (ax, ax2):
        a.set_xlabel("x [m]")
        a.set_ylabel("y [m]")
        a.set_zlabel("z [m]")
        a.set_zlim(0, 4)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "throws.png", dpi=110)
    print(f"wrote {out / 'throws.png'}")
    if args.clip or args.frame:
        try:
            film_reference(lift, with_lift, args.clip, args.frame)
        except render.RenderError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
