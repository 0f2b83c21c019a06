"""Train several seeds at once: one vmapped program, its seed axis sharded over every device.

    python experiments/sweep.py --seeds 0 1 2 --setting multistep [--preset P] [key=value ...]

Every seed runs the same config (``ppt.train``'s presets and overrides) on the same training and
unseen planes; only the agent's RNG differs. The seeds are vmapped inside one ``jit`` and the
seed axis is sharded over the local devices (a ``jax.sharding`` mesh, axis ``seeds``), so 1, 2,
4 or 8 GPUs run the same program and give the same per-seed results.

Several hosts: start the same command on every host with ``--distributed`` (and, outside SLURM or
a TPU pod, ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` set; see
``jax.distributed.initialize``). The mesh then spans every host's devices; process 0 writes.

Writes OUT/seed_<s>/{metrics.csv, eval.csv, evaluation.json, tensorboard/, figures/},
OUT/aggregate.{json,md} (per throw: the mean and spread over seeds, and the pooled mean +- std over
all episodes, beside the paper's numbers), OUT/checkpoint (orbax: the final train states of every
seed, stacked) and OUT/config.json, OUT/versions.json. Sweeps do not resume; ``ppt.train`` runs do.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ppt import checkpoint, report
from ppt.config import PRESETS, configure, keys_help, split_overrides, to_dict
from ppt.host import (
    SPLITS,
    RunLog,
    bound,
    build_fleets,
    compile_together,
    load_vae,
    lowered_chunk,
    practice_source,
    run_chunks,
    run_keys,
    stage,
    to_host,
)
from ppt.learn.config import SETTINGS, ConfigError, TrainConfig
from ppt.learn.learner import make_train
from ppt.versions import versions


def device_count(seeds: int, available: int, requested: int | None = None) -> tuple[int, str | None]:
    """The most devices (at most ``requested``) that divide the seed count, and a warning where
    that leaves some of them idle."""
    wanted = min(requested or available, available)
    count = wanted
    while seeds % count:
        count -= 1
    if count == wanted:
        return count, None
    return count, (
        f"warning: {seeds} seeds do not divide over {wanted} devices: using {count}; "
        f"a multiple of {wanted} seeds would use them all"
    )


def seed_mesh(seeds: int, devices: int | None = None) -> Mesh:
    """A 1-D mesh over the most devices (at most ``devices``) that divide the seed count."""
    available = jax.devices()
    count, warning = device_count(seeds, len(available), devices)
    if warning and jax.process_index() == 0:
        print(warning, file=sys.stderr, flush=True)
    return Mesh(np.array(available[:count]), ("seeds",))


class Swept(NamedTuple):
    """What ``run_sweep`` trained: the final train states (stacked on a leading seed axis), the last
    evaluation's rewards per split (seeds, E, T), the wall time, the mesh, and the training and
    unseen planes' fleets (for a later evaluation on them, without building them again)."""

    states: object
    evals: dict[str, np.ndarray]
    seconds: float
    mesh: Mesh
    fleets: tuple


def run_sweep(
    config: TrainConfig, seeds: list[int], out: Path | None, devices: int | None = None, progress=True
) -> Swept:
    """Train ``seeds`` together, writing per-seed logs under ``out``."""
    process_zero = jax.process_index() == 0
    fleets = build_fleets(config, progress=process_zero)
    trainer = make_train(config, fleets[0], load_vae(config), practice_source(config, fleets[0], progress=process_zero))
    mesh = seed_mesh(len(seeds), devices)
    sharded = NamedSharding(mesh, PartitionSpec("seeds"))
    fleets = jax.device_put(fleets, NamedSharding(mesh, PartitionSpec()))  # every device holds the planes
    keys = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])
    eval_rng = jax.device_put(run_keys(config).evaluation, NamedSharding(mesh, PartitionSpec()))
    started = time.perf_counter()
    with stage("compiling the training step and the evaluation (cached after the first time)", process_zero):
        data = jax.device_put(trainer.data, NamedSharding(mesh, PartitionSpec()))
        states = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)), out_shardings=sharded)(keys, data)
        evaluate = jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, None, None)), out_shardings=sharded)
        programs = compile_together({
            "chunk": lowered_chunk(jax.vmap(trainer.chunk, in_axes=(0, None)), states, data, out_shardings=sharded),
            **{split: evaluate.lower(states, fleet, eval_rng) for split, fleet in zip(SPLITS, fleets)},
        })  # fmt: skip
        chunk, evaluations = bound(programs["chunk"], data), [programs[split] for split in SPLITS]
    logs = [RunLog(out / f"seed_{s}", config.envs) for s in seeds] if out is not None and process_zero else []

    def evaluate_all(states) -> dict[str, np.ndarray]:
        return {split: to_host(e(states, f, eval_rng)) for split, e, f in zip(SPLITS, evaluations, fleets)}

    try:
        states, evals = run_chunks(config, chunk, evaluate_all, states, 0, logs, seeds=len(seeds),
                                   progress=progress and process_zero)  # fmt: skip
    finally:
        for log in logs:
            log.close()
    return Swept(states, evals, time.perf_counter() - started, mesh, fleets)


def aggregate(config: TrainConfig, seeds: list[int], rewards: np.ndarray) -> dict:
    """rewards (seeds, episodes, throws) -> per throw: seed means, their spread, and pooled stats."""
    per_seed = rewards.mean(axis=1)  # (seeds, throws)
    pooled = report.summarize(rewards.reshape(-1, rewards.shape[-1]))
    return {
        "seeds": seeds,
        "per_throw": {
            t: {
                "seed_means": per_seed[:, t - 1].tolist(),
                "mean_over_seeds": float(per_seed[:, t - 1].mean()),
                "std_over_seeds": float(per_seed[:, t - 1].std()),
                "pooled_mean": pooled[t]["mean"],
                "pooled_std": pooled[t]["std"],
            }
            for t in pooled
        },
        "table": report.evaluation_table(config.setting, config.history, pooled),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], epilog=keys_help(), formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("overrides", nargs="*", help="config overrides key=value, anywhere on the line (keys below)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--setting", choices=SETTINGS, default="multistep")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--devices", type=int, help="use at most this many devices (default: all)")
    p.add_argument("--distributed", action="store_true", help="jax.distributed.initialize() first (several hosts)")
    p.add_argument("--out", type=Path)
    p.add_argument("--no-progress", action="store_true")
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    if args.distributed:
        jax.distributed.initialize()
    try:
        config = configure(args.preset, args.setting, args.overrides + overrides)
        if len(set(args.seeds)) != len(args.seeds):
            raise ConfigError(f"seeds must be distinct, got {args.seeds}")
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"sweep-{config.setting}-{time.strftime('%Y%m%d-%H%M%S')}"
    if jax.process_index() == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(to_dict(config), indent=2))
        (out / "versions.json").write_text(json.dumps(versions(), indent=2))
    states, evals, seconds, mesh, _ = run_sweep(config, args.seeds, out, args.devices, not args.no_progress)
    checkpoint.save(out / "checkpoint", states)  # every seed's final train state, stacked on axis 0
    if jax.process_index() != 0:
        return 0
    for i, s in enumerate(args.seeds):
        summary = {split: report.summarize(r[i]) for split, r in evals.items()}
        (out / f"seed_{s}" / "evaluation.json").write_text(json.dumps(summary, indent=2))
        report.plot_learning_curves(out / f"seed_{s}")
    result = aggregate(config, args.seeds, evals["unseen"])
    result.update({
        "devices": [str(d) for d in mesh.devices.flat], "seconds": seconds,
        "seeds_per_second": len(args.seeds) / seconds, "throws": config.throws * len(args.seeds),
    })  # fmt: skip
    (out / "aggregate.json").write_text(json.dumps(result, indent=2))
    (out / "aggregate.md").write_text(
        f"# {config.setting}, n = {config.history}, seeds {args.seeds}, {config.evaluation.episodes} episodes each "
        f"on {config.evaluation.designs} unseen planes (pooled over seeds)\n\n{result['table']}\n"
    )
    print(result["table"])
    print(f"{len(args.seeds)} seeds on {mesh.devices.size} device(s) in {seconds:.1f} s; results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
