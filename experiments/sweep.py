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

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tensorboardX import SummaryWriter

from ppt import checkpoint, report
from ppt.config import PRESETS, SETTINGS, ConfigError, TrainConfig, override, preset, to_dict
from ppt.learner import make_train
from ppt.train import CSVLog, build_fleets, default_preset, eval_rows, load_vae, metric_rows, write_scalars
from ppt.versions import versions


def seed_mesh(seeds: int, devices: int | None = None) -> Mesh:
    """A 1-D mesh over the most devices (at most ``devices``) that divide the seed count."""
    available = jax.devices()
    count = min(devices or len(available), len(available))
    while seeds % count:
        count -= 1
    return Mesh(np.array(available[:count]), ("seeds",))


def _host(x) -> np.ndarray:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def run_sweep(config: TrainConfig, seeds: list[int], out: Path | None, devices: int | None = None, progress=True):
    """Train ``seeds`` together, writing per-seed logs under ``out``; returns the final train states
    (stacked on a leading seed axis), the last evaluation's rewards, the wall time and the mesh."""
    fleets = build_fleets(config)
    trainer = make_train(config, fleets[0], load_vae(config))
    mesh = seed_mesh(len(seeds), devices)
    sharded = NamedSharding(mesh, PartitionSpec("seeds"))
    fleets = jax.device_put(fleets, NamedSharding(mesh, PartitionSpec()))  # every device holds the planes
    keys = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])
    init = jax.jit(jax.vmap(trainer.init), out_shardings=sharded)
    chunk = jax.jit(jax.vmap(trainer.chunk), in_shardings=(sharded,), out_shardings=sharded, donate_argnums=0)
    evaluate = jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, None, None)), out_shardings=sharded)
    eval_rng = jax.device_put(jax.random.PRNGKey(config.eval_seed), NamedSharding(mesh, PartitionSpec()))
    process_zero = jax.process_index() == 0
    csvs = {}
    if out is not None and process_zero:
        for s in seeds:
            (out / f"seed_{s}").mkdir(parents=True, exist_ok=True)
            csvs[s] = (CSVLog(out / f"seed_{s}" / "metrics.csv"), CSVLog(out / f"seed_{s}" / "eval.csv"),
                       SummaryWriter(str(out / f"seed_{s}" / "tensorboard")))  # fmt: skip

    from tqdm import tqdm

    started = time.perf_counter()
    states = init(keys)
    bar = tqdm(total=config.throws * len(seeds), unit="throw", disable=not (progress and process_zero))
    for index in range(config.chunks):
        states, metrics = chunk(states)
        metrics = {k: _host(v) for k, v in metrics.items()}
        step = (index + 1) * config.log_every
        last = index + 1 == config.chunks
        evals = None
        if (index + 1) % config.eval_every == 0 or last:
            evals = {
                split: _host(evaluate(states, fleet, eval_rng)) for split, fleet in zip(("train", "unseen"), fleets)
            }
        for i, s in enumerate(seeds):
            if s in csvs:
                rows = metric_rows({k: v[i] for k, v in metrics.items()}, step - config.log_every, config.envs)
                csvs[s][0].write(rows)
                write_scalars(csvs[s][2], rows)
                if evals is not None:
                    csvs[s][1].write(eval_rows({k: v[i] for k, v in evals.items()}, step, config.envs))
        bar.set_postfix({"miss_m": f"{float(np.nanmean(metrics['miss'][:, -1])):.2f}"})
        bar.update(config.log_every * config.envs * len(seeds))
    bar.close()
    seconds = time.perf_counter() - started
    for logs in csvs.values():
        logs[2].close()
    return states, evals, seconds, mesh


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
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--setting", choices=SETTINGS, default="multistep")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--devices", type=int, help="use at most this many devices (default: all)")
    p.add_argument("--distributed", action="store_true", help="jax.distributed.initialize() first (several hosts)")
    p.add_argument("--out", type=Path)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_intermixed_args(argv)
    if args.distributed:
        jax.distributed.initialize()
    try:
        config = override(
            preset(default_preset() if args.preset == "auto" else args.preset, args.setting), args.overrides
        )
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
    states, evals, seconds, mesh = run_sweep(config, args.seeds, out, args.devices, not args.no_progress)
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
        f"# {config.setting}, n = {config.history}, seeds {args.seeds}, {config.eval_episodes} episodes each "
        f"on {config.eval_designs} unseen planes (pooled over seeds)\n\n{result['table']}\n"
    )
    print(result["table"])
    print(f"{len(args.seeds)} seeds on {mesh.devices.size} device(s) in {seconds:.1f} s; results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
