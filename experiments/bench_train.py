"""Training speed: the fused step, a whole run end to end, and many seeds against one.

    python experiments/bench_train.py [--preset fast] [--seeds 16] [--json out.json] [key=value ...]

Without a GPU the default is a few minutes' worth: the cpu preset with ``episodes=256`` and 2
seeds (compile dominates there; overrides and ``--seeds`` change it).

In one process, for the config's multistep setting: (1) compile time and steady wall time of
one chunk of fused steps, as throws/s; (2) ``jax.jit(train)`` for the whole run (the paper's
15000 episodes x 6 throws under ``fast``), compile and run timed apart and together; (3) the same
run for ``--seeds`` seeds vmapped, against one seed's time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from ppt.config import PRESETS, configure, default_preset, split_overrides, to_dict
from ppt.host import build_fleets, load_vae, practice_source
from ppt.learn.learner import make_train
from ppt.report import write_json
from ppt.versions import versions

CPU_DEFAULT = ["episodes=256"]  # before the user's overrides, which win


def _timed(fn, *args):
    started = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - started


def _compile(fn, *args):
    started = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value (python -m ppt.train --help lists them)")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--setting", default="multistep")
    p.add_argument("--seeds", type=int, help="seeds vmapped against one (default: 16 with a GPU, 2 without)")
    p.add_argument("--skip-full", action="store_true", help="only the fused step")
    p.add_argument("--json", type=Path)
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    on_cpu = default_preset() == "cpu"
    args.seeds = args.seeds or (2 if on_cpu else 16)
    small = CPU_DEFAULT if on_cpu and args.preset == "auto" else []
    config = configure(args.preset, args.setting, small + args.overrides + overrides)
    fleets = build_fleets(config)
    trainer = make_train(config, fleets[0], load_vae(config), practice_source(config, fleets[0]))
    key = jax.random.PRNGKey(0)
    result = {"config": to_dict(config), "device": str(jax.devices()[0]), "date": time.strftime("%Y-%m-%d"),
              "versions": versions(), "throws_per_run": config.throws, "steps_per_run": config.steps}  # fmt: skip

    def record(stage: str, figures: dict) -> None:
        """A stage's figures, printed and written at once: a run cut short keeps the stages it finished."""
        result[stage] = figures
        print(json.dumps(figures), flush=True)
        if args.json:
            write_json(args.json, result)

    data = trainer.data
    state = jax.jit(trainer.init)(key, data)
    chunk, compile_chunk = _compile(trainer.chunk, state, data)
    (state, _), _ = _timed(chunk, state, data)  # warm
    (state, _), seconds = _timed(chunk, state, data)
    record("fused_step", {
        "compile_s": compile_chunk, "steps": config.log_every, "seconds": seconds,
        "seconds_per_step": seconds / config.log_every, "throws_per_s": config.log_every * config.envs / seconds,
    })  # fmt: skip

    if not args.skip_full:
        started = time.perf_counter()
        train, compile_one = _compile(trainer.train, key, data)
        (_, metrics), run_one = _timed(train, key, data)
        record("one_seed", {"compile_s": compile_one, "run_s": run_one, "end_to_end_s": time.perf_counter() - started,
                            "throws_per_s": config.throws / run_one,
                            "final_miss_m": float(np.mean(np.asarray(metrics["miss"])[-config.episode_throws :]))})  # fmt: skip
        keys = jax.random.split(key, args.seeds)
        started = time.perf_counter()
        train_many, compile_many = _compile(jax.vmap(trainer.train, in_axes=(0, None)), keys, data)
        _, run_many = _timed(train_many, keys, data)
        record("many_seeds", {"seeds": args.seeds, "compile_s": compile_many, "run_s": run_many,
                              "end_to_end_s": time.perf_counter() - started, "time_ratio_vs_one_seed": run_many / run_one,
                              "throws_per_s": args.seeds * config.throws / run_many})  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
