"""Arm throws in one jitted call: B arms swing, let their planes go, and the planes fly.

    python experiments/bench_arm.py --arms 4096 --json docs/arm/bench_gpu.json   # the target: under 1 s on one H100
    python experiments/bench_arm.py --arms 8 --repeats 1 --json arm.json          # a CPU's small check

Each arm swings from near the home posture by a random change within the joints' ranges, over
1.2 times its shortest minimum-jerk duration, and lets go at 60% of it (``ppt.sim.arm.arm_throws``:
MJX's steps of the arm, the release as the launch with the hand's spin, the flight of a random
design to a target 5 m ahead). Reports the first call's seconds (compiling included), the timed
calls' (min and median) and arm throws per second.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ppt.report import write_json
from ppt.sim import arm
from ppt.sim.design_model import design_fleet, template_fleet
from ppt.sim.plane import sample_designs
from ppt.sim.throw import FlightConfig
from ppt.versions import versions

TARGET = (0.0, 5.0, 0.5)  # m, ahead of the arm's base


def swings(arms: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random swings within the joints' ranges: start, end (B, 7), duration and release time (B,)."""
    rng = np.random.default_rng(seed)
    start = np.clip(arm.HOME + rng.uniform(-0.2, 0.2, (arms, 7)), arm.LOWER, arm.UPPER)
    end = np.clip(start + rng.uniform(-0.8, 0.8, (arms, 7)), arm.LOWER, arm.UPPER)
    duration = 1.2 * np.array([arm.shortest_duration(s, e) for s, e in zip(start, end)])
    return {"start": start, "end": end, "duration": duration, "release_time": 0.6 * duration}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arms", type=int, default=4096)
    p.add_argument("--repeats", type=int, default=3, help="timed calls after the first")
    p.add_argument("--json", type=Path, required=True)
    args = p.parse_args(argv)
    if args.arms < 1 or args.repeats < 1:
        raise SystemExit("error: --arms and --repeats must be >= 1")
    _, m = arm.build_arm()
    swing = {k: jnp.asarray(v, jnp.float32) for k, v in swings(args.arms).items()}
    steps = int(np.ceil(float(swing["release_time"].max()) / arm.TIMESTEP)) + 1
    fleet = jax.jit(design_fleet)(sample_designs(jax.random.PRNGKey(0), args.arms).vertices, template_fleet())
    target = jnp.broadcast_to(jnp.asarray(TARGET, jnp.float32), (args.arms, 3))

    def call():
        started = time.perf_counter()
        release, flight = jax.block_until_ready(
            arm.arm_throws(m, fleet, **swing, target=target, flight=FlightConfig(), steps=steps)
        )
        return time.perf_counter() - started, release, flight

    first, release, flight = call()
    timed = [call()[0] for _ in range(args.repeats)]
    speed = np.linalg.norm(np.asarray(release.velocity), axis=-1)
    result = {
        "command": ["experiments/bench_arm.py", *(sys.argv[1:] if argv is None else argv)],
        "device": jax.devices()[0].device_kind, "date": time.strftime("%Y-%m-%d"), "versions": versions(),
        "arms": args.arms, "arm_steps": steps, "first_call_s": first, "timed_s": timed,
        "min_s": min(timed), "median_s": statistics.median(timed), "throws_per_s": args.arms / min(timed),
        "release_speed_m_s": {"min": float(speed.min()), "median": float(np.median(speed)), "max": float(speed.max())},
        "landed_share": float(np.mean(np.asarray(flight.landed))),
    }  # fmt: skip
    write_json(args.json, result)
    print(f"{args.arms} arm throws ({steps} arm steps, then the flights): first call {first:.1f} s, "
          f"then {min(timed):.3f} s (min of {args.repeats}), {result['throws_per_s']:.0f} throws/s", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
