"""Throughput of ppt's batched throws against MuJoCo C's ``mujoco.rollout``, in one run.

Both fly the same designs with the same integrator, time step, number of steps and ellipsoid
fluid model. ppt's figure includes everything a throw does: lift, the ground test, the
minimal-distance bookkeeping and the subsampled trajectory. Reports plane-steps per second,
per-step latency (wall time of one batched step) and compile time, and the ratio to MuJoCo C
using every CPU thread of this machine.

    python experiments/bench_sim.py                    # sizes that suit the backend
    python experiments/bench_sim.py --batches 64 1024 --json docs/bench_sim_cpu.json
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from ppt.report import write_json
from ppt.sim.model import PhysicsConfig, build_fleet, build_mj_model
from ppt.sim.plane import sample_designs
from ppt.sim.throw import FlightConfig, launch_from_action, throw
from ppt.versions import versions

LAUNCH_HEIGHT = 100.0  # m


def bench_ppt(batch: int, steps: int, distinct: int, physics: PhysicsConfig, unroll: int, repeats: int) -> dict:
    designs = sample_designs(jax.random.PRNGKey(0), distinct)
    fleet = build_fleet(designs, physics)
    config = FlightConfig(max_time=steps * physics.timestep, record_points=64)
    every = config.record_every(physics.timestep)
    total_steps = every * (config.record_points - 1)
    actions = jax.random.uniform(
        jax.random.PRNGKey(1), (batch, 3), minval=jnp.array([0.0, -20, 5]), maxval=jnp.array([20.0, 20, 10])
    )
    # Launched high enough that no plane lands within the steps: every batch runs all of them.
    launch = launch_from_action(actions, jnp.array([0.0, 0.0, LAUNCH_HEIGHT]))
    target = jnp.array([0.0, 8.0, LAUNCH_HEIGHT - 2.0])
    index = jnp.arange(batch) % distinct

    @jax.jit
    def run(launch):
        return throw(fleet.take(index), launch, target, config, unroll=unroll).min_distance

    t0 = time.perf_counter()
    compiled = run.lower(launch).compile()
    compile_s = time.perf_counter() - t0
    compiled(launch).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        compiled(launch).block_until_ready()
        times.append(time.perf_counter() - t0)
    wall = float(np.median(times))
    return {
        "batch": batch,
        "steps": total_steps,
        "wall_s": wall,
        "plane_steps_per_s": batch * total_steps / wall,
        "step_latency_us": wall / total_steps * 1e6,
        "compile_s": compile_s,
        "unroll": unroll,
    }


def bench_mujoco(batch: int, steps: int, distinct: int, physics: PhysicsConfig, threads: int) -> dict:
    designs = sample_designs(jax.random.PRNGKey(0), distinct)
    models = [build_mj_model(designs[i], physics) for i in range(distinct)]
    data = mujoco.MjData(models[0])
    rng = np.random.default_rng(1)
    states = []
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    for _ in range(batch):
        pitch, speed = np.deg2rad(rng.uniform(0, 20)), rng.uniform(5, 10)
        data.qpos[:] = [0, 0, LAUNCH_HEIGHT, np.cos(pitch / 2), np.sin(pitch / 2), 0, 0]
        data.qvel[:] = [0, speed * np.cos(pitch), speed * np.sin(pitch), 0, 0, 0]
        state = np.zeros(mujoco.mj_stateSize(models[0], spec))
        mujoco.mj_getState(models[0], data, state, spec)
        states.append(state)
    batch_models = [models[i % distinct] for i in range(batch)]
    datas = [mujoco.MjData(models[0]) for _ in range(threads)]
    out = np.zeros((batch, steps, len(states[0])))
    rollout.rollout(batch_models[:threads], datas, np.asarray(states[:threads]), nstep=10)  # warm the pool
    t0 = time.perf_counter()
    rollout.rollout(batch_models, datas, np.asarray(states), nstep=steps, state=out)
    wall = time.perf_counter() - t0
    return {
        "batch": batch,
        "steps": steps,
        "wall_s": wall,
        "plane_steps_per_s": batch * steps / wall,
        "threads": threads,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    on_gpu = jax.default_backend() == "gpu"
    parser.add_argument("--batches", type=int, nargs="+", default=[64, 1024, 16384, 65536] if on_gpu else [64, 1024])
    parser.add_argument("--steps", type=int, default=500, help="physics steps per throw")
    parser.add_argument("--distinct", type=int, default=256, help="distinct designs, tiled over the batch")
    parser.add_argument("--unroll", type=int, nargs="+", default=[1])
    parser.add_argument("--mujoco-max-batch", type=int, default=16384 if on_gpu else 1024)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()

    physics = PhysicsConfig()
    threads = os.cpu_count() or 1
    rows = []
    for batch in args.batches:
        distinct = min(batch, args.distinct)
        ref = bench_mujoco(batch, args.steps, distinct, physics, threads) if batch <= args.mujoco_max_batch else None
        for unroll in args.unroll:
            ours = bench_ppt(batch, args.steps, distinct, physics, unroll, args.repeats)
            ours["mujoco_c"] = ref
            ours["ratio_vs_mujoco_c"] = ours["plane_steps_per_s"] / ref["plane_steps_per_s"] if ref else None
            rows.append(ours)
            ratio = f"{ours['ratio_vs_mujoco_c']:7.1f}x" if ref else "      -"
            print(
                f"batch {batch:6d} unroll {unroll}: {ours['plane_steps_per_s']:10.3e} plane-steps/s, "
                f"{ours['step_latency_us']:8.1f} us/step, compile {ours['compile_s']:5.1f} s | "
                f"mujoco.rollout ({threads} threads) {ref['plane_steps_per_s'] if ref else float('nan'):10.3e} | {ratio}",
                flush=True,
            )
    report = {
        "date": datetime.date.today().isoformat(),
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_threads": threads,
        "physics": {"integrator": physics.integrator, "timestep": physics.timestep, "fluid": physics.fluid_model},
        "versions": versions(),
        "rows": rows,
    }
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
