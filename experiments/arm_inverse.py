"""Asked against achieved launches: the arm's motion for each launch, flown in MJX.

    python experiments/arm_inverse.py --launches 1024 --json docs/arm/inverse_cpu.json --figure docs/arm/inverse.png

Draws ``--launches`` launches uniformly over the task's pitch and yaw and over speeds from the task's
lowest to ``--top-speed`` (the arm's joints give at most about 3.5 m/s: ``docs/arm.md``; the rest of
the task's speeds are out of reach by the velocity limits alone). For each, ``ppt.sim.arm_inverse``
solves for the release state (the kinematics through JAX, from ``--starts`` postures); a launch is
*reachable* where that state meets it within ``--aim`` (in units of 1 degree and 0.1 m/s) inside the
joints' limits. The reachable launches' swings are flown (MJX on a GPU, MuJoCo C on a CPU: ``--engine``)
and corrected ``--rounds`` times, and
the achieved release is compared with the asked launch: speed within 0.1 m/s and pitch, yaw, roll and
the velocity's angle to the nose within 1 degree is the issue's tolerance. The reachable share of
the task's whole (pitch, yaw, speed) box is the drawn share times the drawn speeds' part of the box.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ppt.learn.task import TaskConfig
from ppt.report import finish_figure, write_json
from ppt.sim import arm
from ppt.sim import arm_inverse as inv
from ppt.versions import versions

ERRORS = ("speed", "pitch", "yaw", "roll", "slip")


def draw_launches(count: int, top_speed: float, seed: int, task: TaskConfig) -> np.ndarray:
    """(count, 3) launches: pitch and yaw uniform over the task's bounds, speed from its lowest to ``top_speed``."""
    rng = np.random.default_rng(seed)
    (p0, p1), (y0, y1), (s0, _) = task.bounds.pitch, task.bounds.yaw, task.bounds.speed
    return np.stack([rng.uniform(p0, p1, count), rng.uniform(y0, y1, count), rng.uniform(s0, top_speed, count)], -1)


def summary(errors: dict[str, np.ndarray], within: np.ndarray) -> dict:
    """Per error: the median, the 90th percentile and the largest; and the share within the tolerance."""
    out = {
        k: {q: float(np.quantile(v, p)) for q, p in (("median", 0.5), ("p90", 0.9), ("max", 1.0))}
        for k, v in errors.items()
        if v.size
    }
    return {"errors": out, "within_share": float(np.mean(within)) if within.size else 0.0}


def measure(
    launches: np.ndarray, starts: int, iterations: int, aim_limit: float, rounds: tuple[int, ...], engine: str
) -> dict:
    model, m = arm.build_arm()
    chain = inv.chain_of(model)
    swings = inv.mjx_swings(m) if engine == "mjx" else inv.c_swings(model)
    started = time.perf_counter()
    postures = jnp.asarray(inv.starting_postures(starts), jnp.float32)
    aim = jax.block_until_ready(inv.solve_release(chain, jnp.asarray(launches, jnp.float32), postures, iterations))
    solve_s = time.perf_counter() - started
    reachable = np.asarray(aim.miss) <= aim_limit
    print(f"release states for {len(launches)} launches in {solve_s:.1f} s (compiling included): "
          f"{reachable.sum()} reachable within {aim_limit}", file=sys.stderr)  # fmt: skip
    chosen = jax.tree.map(lambda x: x[reachable], aim)
    asked = jnp.asarray(launches[reachable], jnp.float32)
    result = {
        "solve_s": solve_s,
        "reachable": reachable.tolist(),
        "aim_miss": np.asarray(aim.miss).tolist(),
        "rounds": {},
    }
    for r in rounds if reachable.any() else ():
        started = time.perf_counter()
        motion = inv.realise(swings, chosen, rounds=r)
        errors = inv.launch_errors(jax.block_until_ready(motion.release), asked)
        within = np.asarray(errors.within())
        got = {k: np.asarray(getattr(errors, k)) for k in ERRORS}
        result["rounds"][str(r)] = {
            **summary(got, within), "seconds": time.perf_counter() - started, "within": within.tolist(),
            "per_launch": {k: v.tolist() for k, v in got.items()},
            "peak_torque_share": np.asarray(motion.release.peak_torque / arm.TORQUE).max(axis=-1).tolist(),
            "duration": np.asarray(motion.duration).tolist(),
        }  # fmt: skip
        print(f"  {r} correction rounds: {within.mean():.1%} within 0.1 m/s and 1 degree "
              f"({time.perf_counter() - started:.0f} s)", file=sys.stderr)  # fmt: skip
    return result


def figure(result: dict, path: Path) -> None:
    import matplotlib.pyplot as plt  # ppt.report chose the Agg backend

    launches = np.asarray(result["launches"])
    reachable = np.asarray(result["reachable"])
    last = result["rounds"][max(result["rounds"], key=int)] if result["rounds"] else {"within": []}
    within = np.asarray(last["within"], bool)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(launches[~reachable, 0], launches[~reachable, 2], ".", color="lightgray", label="no release state found")
    shown = launches[reachable]
    ax.plot(shown[within, 0], shown[within, 2], ".", color="tab:green", label="achieved within 0.1 m/s, 1 degree")
    ax.plot(shown[~within, 0], shown[~within, 2], "x", color="tab:red", label="reachable, achieved outside")
    path.parent.mkdir(parents=True, exist_ok=True)
    labels = ("asked pitch (degrees)", "asked speed (m/s)", "Launches the arm gives (the task's speeds reach 12 m/s)")
    finish_figure(fig, ax, path, *labels)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--launches", type=int, default=512)
    p.add_argument("--top-speed", type=float, default=3.6, help="m/s: the drawn speeds' top")
    p.add_argument("--starts", type=int, default=inv.STARTS, help="starting postures of the release-state solve")
    p.add_argument("--iterations", type=int, default=inv.ITERATIONS, help="Levenberg-Marquardt steps from each start")
    p.add_argument("--engine", choices=("auto", "mjx", "c"), default="auto",
                   help="who flies the swings: MJX (auto on a GPU) or MuJoCo C (auto on a CPU)")  # fmt: skip
    p.add_argument(
        "--aim",
        type=float,
        default=inv.REACHABLE,
        help="reachable: the release state's miss within this (1 deg, 0.1 m/s)",
    )
    p.add_argument("--rounds", type=int, nargs="+", default=[0, 3], help="correction rounds to measure")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path)
    p.add_argument("--figure", type=Path)
    args = p.parse_args(argv)
    task = TaskConfig()
    if min(args.launches, args.starts, args.iterations) < 1 or args.aim <= 0 or min(args.rounds) < 0:
        p.error("--launches, --starts and --iterations must be >= 1, --aim > 0, --rounds >= 0")
    engine = args.engine if args.engine != "auto" else ("c" if jax.default_backend() == "cpu" else "mjx")
    if not task.bounds.speed[0] < args.top_speed <= task.bounds.speed[1]:
        p.error(f"--top-speed must be inside the task's speeds {task.bounds.speed}")
    launches = draw_launches(args.launches, args.top_speed, args.seed, task)
    started = time.perf_counter()
    result = {
        "command": " ".join(["python", "experiments/arm_inverse.py", *(sys.argv[1:] if argv is None else argv)]),
        "device": jax.devices()[0].device_kind, "launches": launches.tolist(), "top_speed": args.top_speed,
        "starts": args.starts, "iterations": args.iterations, "engine": engine, "aim_limit": args.aim, "task_bounds": [task.bounds.pitch, task.bounds.yaw, task.bounds.speed],
        **measure(launches, args.starts, args.iterations, args.aim, tuple(args.rounds), engine), "versions": versions(),
    }  # fmt: skip
    (s0, s1), drawn = task.bounds.speed, float(np.mean(result["reachable"]))
    result["reachable_drawn_share"] = drawn
    result["reachable_box_share"] = drawn * (args.top_speed - s0) / (s1 - s0)
    result["seconds"] = time.perf_counter() - started
    reached = np.asarray(launches)[np.asarray(result["reachable"])]
    result["fastest_reachable"] = float(reached[:, 2].max()) if len(reached) else None
    last = result["rounds"].get(str(max(args.rounds)), {"within_share": 0.0})
    print(f"reachable: {drawn:.1%} of the drawn launches, {result['reachable_box_share']:.2%} of the task's box; "
          f"achieved within 0.1 m/s and 1 degree: {last['within_share']:.1%} of the reachable")  # fmt: skip
    if args.json:
        write_json(args.json, result)
    if args.figure:
        figure(result, args.figure)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
