"""3D trajectories of random designs and of the report's reference throw, with and without lift.

Writes a PNG (default docs/figures/throws.png) and prints the reference throw's glide distance
with MuJoCo's ellipsoid model (lift) and with its inertia-box model (drag only).

    python experiments/plot_throws.py [--designs 8] [--out docs/figures/throws.png]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ppt.model import PhysicsConfig, build_fleet  # noqa: E402
from ppt.plane import base_design, sample_designs, vertex_index  # noqa: E402
from ppt.rotation import axis_angle  # noqa: E402
from ppt.throw import Flight, Launch, launch_from_action, throw  # noqa: E402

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


def _draw(ax, flight: Flight, colors, labels) -> None:
    for traj, mask, color, label in zip(np.asarray(flight.trajectory), np.asarray(flight.mask), colors, labels):
        p = traj[mask, :3]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color, label=label, lw=1.5)
        ax.scatter(*p[-1], color=color, s=12)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--designs", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="docs/figures/throws.png")
    args = parser.parse_args()

    lift = PhysicsConfig()
    drag_only = dataclasses.replace(lift, fluid_model="inertia_box")
    with_lift, without_lift = reference_flight(lift), reference_flight(drag_only)
    reach = [float(np.linalg.norm(np.asarray(f.landing_position[0, :2]))) for f in (with_lift, without_lift)]
    print(
        f"reference throw, base design: {reach[0]:.2f} m with lift (ellipsoid model), {reach[1]:.2f} m drag only (inertia box)"
    )

    designs = sample_designs(jax.random.PRNGKey(args.seed), args.designs)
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
    ax.set_xlim(-2, 2)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    cmap = plt.get_cmap("viridis")
    span = np.ptp(winglet) or 1.0
    colors = [cmap((w - winglet.min()) / span) for w in winglet]
    _draw(ax2, random_flights, colors, [f"winglet z {w * 1000:.1f} mm" for w in winglet])
    ax2.set_title(f"{args.designs} random designs, 8 m/s level launch\n(colour: mean winglet tip height C/C' z)")
    ax2.legend(loc="upper left", fontsize=7)
    for a in (ax, ax2):
        a.set_xlabel("x [m]")
        a.set_ylabel("y [m]")
        a.set_zlabel("z [m]")
        a.set_zlim(0, 4)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
