"""Which of the task's launches the arm can give: the fastest release along the plane's nose, by pitch.

    python experiments/arm_reach.py --samples 100000 --json docs/arm/reach_cpu.json --figure docs/arm/reach.png

At each of ``--samples`` random postures within the joints' ranges, ``ppt.sim.arm.release_bound``
solves for the fastest release along the plane's nose that the joints' velocity limits allow (a
linear programme in the joint speeds). Only postures whose plane is level within ``--roll``
degrees count: ppt's launches have no roll. Per ``--bin``-degree bin of the nose's pitch across the
task's pitch bounds, the best sampled posture is then improved by a local search over the posture
(Powell's method, the bin and the roll held by penalties). Joint 1 turns the whole arm about the
vertical, so the yaw is free within its range; the launch point is where the arm's base is put.

What a bin's speed is: the fastest release at any posture found (a lower bound on the best posture's),
within the velocity limits only (an upper bound on what a swing from rest reaches there, which must
also keep to the ranges and torques on its way). Any slower release along the same nose is within
the limits too, so the share of the task's (pitch, speed) box the limits allow is, per bin, the part
of the speed bounds below the bin's speed; its mean over the bins is the reachable share reported.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
from scipy.optimize import minimize

from ppt.learn.task import TaskConfig
from ppt.report import finish_figure, write_json
from ppt.sim import arm
from ppt.versions import versions


def bounds_of(model, data, postures: np.ndarray) -> dict[str, np.ndarray]:
    """``release_bound`` at each posture (N, 7): speed, pitch, yaw, roll and spin (N,) each."""
    found = [arm.release_bound(model, data, q) for q in postures]
    return {k: np.array([getattr(b, k) for b in found]) for k in ("speed", "pitch", "yaw", "roll", "spin")}


def improved(model, data, start: np.ndarray, pitch_range: tuple[float, float], roll: float) -> tuple[float, np.ndarray]:
    """A local search from posture ``start`` for a faster level release with its pitch in ``pitch_range``:
    (its speed, its posture); penalties hold the pitch and the roll, the posture is clipped to the ranges."""
    low, high = pitch_range

    def loss(q):
        b = arm.release_bound(model, data, np.clip(q, arm.LOWER, arm.UPPER))
        off = max(0.0, low - b.pitch, b.pitch - high) + max(0.0, abs(b.roll) - roll)
        return -b.speed + 0.5 * off

    result = minimize(loss, start, method="Powell", options={"maxfev": 1500, "xtol": 1e-3, "ftol": 1e-4})
    q = np.clip(result.x, arm.LOWER, arm.UPPER)
    b = arm.release_bound(model, data, q)
    ok = low <= b.pitch <= high and abs(b.roll) <= roll
    return (b.speed, q) if ok else (-np.inf, q)


def reach(samples: int, seed: int, roll: float, width: float, task: TaskConfig) -> dict:
    model = arm.build_arm_spec().compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    postures = rng.uniform(arm.LOWER, arm.UPPER, (samples, 7))
    started = time.perf_counter()
    found = bounds_of(model, data, postures)
    level = np.abs(found["roll"]) <= roll
    print(f"{samples} postures in {time.perf_counter() - started:.0f} s; {level.mean():.1%} level within {roll} deg, "
          f"fastest release {found['speed'].max():.2f} m/s (level: {found['speed'][level].max():.2f})", file=sys.stderr)  # fmt: skip
    p_low, p_high = task.bounds.pitch
    s_low, s_high = task.bounds.speed
    bins = []
    for low in np.arange(p_low, p_high, width):
        high = min(low + width, p_high)
        inside = level & (found["pitch"] >= low) & (found["pitch"] < high)
        sampled, speed, posture = 0.0, 0.0, None
        if inside.any():
            best = np.flatnonzero(inside)[np.argmax(found["speed"][inside])]
            sampled = speed = float(found["speed"][best])
            better, q = improved(model, data, postures[best], (float(low), float(high)), roll)
            speed, posture = (better, q) if better > speed else (speed, postures[best])
        share = float(np.clip((speed - s_low) / (s_high - s_low), 0.0, 1.0))
        bins.append({
            "pitch": [float(low), float(high)], "postures": int(inside.sum()), "sampled_speed": sampled,
            "speed": speed, "posture": None if posture is None else posture.tolist(), "speed_share": share,
        })  # fmt: skip
        print(f"  pitch {low:+.0f} to {high:+.0f} deg: {inside.sum()} postures, {sampled:.2f} m/s sampled, "
              f"{speed:.2f} m/s improved", file=sys.stderr)  # fmt: skip
    return {
        "samples": samples, "seed": seed, "roll_limit": roll, "bin": width,
        "level_share": float(level.mean()), "fastest": float(found["speed"].max()),
        "fastest_level": float(found["speed"][level].max()),
        "spin_at_fastest_level": float(found["spin"][level][np.argmax(found["speed"][level])]),
        "velocity_limit": arm.VELOCITY.tolist(), "task_pitch": [p_low, p_high], "task_speed": [s_low, s_high],
        "bins": bins, "reachable_share": float(np.mean([b["speed_share"] for b in bins])),
        "seconds": time.perf_counter() - started,
    }  # fmt: skip


def figure(result: dict, path: Path) -> None:
    import matplotlib.pyplot as plt  # ppt.report chose the Agg backend

    mid = [np.mean(b["pitch"]) for b in result["bins"]]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    (p0, p1), (s0, s1) = result["task_pitch"], result["task_speed"]
    ax.fill_between([p0, p1], s0, s1, color="tab:blue", alpha=0.15, label="the task's launches")
    ax.plot(mid, [b["sampled_speed"] for b in result["bins"]], "o", color="gray", label="best sampled posture")
    ax.plot(mid, [b["speed"] for b in result["bins"]], "o-", color="tab:red", label="after the local search")
    ax.set_ylim(0, s1 + 0.5)
    path.parent.mkdir(parents=True, exist_ok=True)
    labels = (
        "launch pitch (degrees)",
        "fastest release (m/s)",
        "The arm's fastest level release within its joints' velocity limits",
    )
    finish_figure(fig, ax, path, *labels)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=100_000, help="random postures")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--roll", type=float, default=10.0, help="degrees: the plane counts as level within this")
    p.add_argument("--bin", type=float, default=5.0, help="degrees of pitch per bin")
    p.add_argument("--json", type=Path)
    p.add_argument("--figure", type=Path)
    args = p.parse_args(argv)
    if args.samples < 1 or args.bin <= 0 or args.roll <= 0:
        p.error("--samples must be >= 1, --bin and --roll > 0")
    result = {
        "command": " ".join(["python", "experiments/arm_reach.py", *(sys.argv[1:] if argv is None else argv)]),
        **reach(args.samples, args.seed, args.roll, args.bin, TaskConfig()), "versions": versions(),
    }  # fmt: skip
    print(
        f"reachable share of the task's (pitch, speed) box within the velocity limits: {result['reachable_share']:.1%}"
    )
    if args.json:
        write_json(args.json, result)
    if args.figure:
        figure(result, args.figure)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
