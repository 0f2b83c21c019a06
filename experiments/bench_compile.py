"""What the main job compiles, program by program: tracing and lowering apart from XLA's compile.

    python experiments/bench_compile.py --json docs/bench/compile_cpu.json            # the preset of this machine
    python experiments/bench_compile.py --preset fast designs=40 --json compile.json  # the GPU's programs, smaller stores

The programs of ``python -m ppt.train``: the initial state (with the estimator's pretraining),
the training chunk, the evaluation and the final best-launch search (``ppt.host.default_search``),
each lowered and compiled once with the persistent compilation cache off, so every figure is a cold
compile. Per program: seconds to lower (trace to StableHLO), seconds to compile, and the size of the
lowered text (a program that embeds arrays as constants grows with them). Config overrides size the
stores: the programs' shapes follow ``designs`` and ``estimator.designs``, their structure does not.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

from ppt import oracle
from ppt.config import PRESETS, configure, default_preset, split_overrides, to_dict
from ppt.host import build_fleets, default_search, load_vae, practice_source, run_keys
from ppt.learn import evaluation
from ppt.learn.learner import make_train
from ppt.report import write_json
from ppt.versions import versions


def lowered_and_compiled(fn, *args, static_argnums=()) -> dict:
    """Seconds to lower and to compile ``jax.jit(fn)`` on ``args``, and the lowered text's length."""
    started = time.perf_counter()
    lowered = jax.jit(fn, static_argnums=static_argnums).lower(*args)
    lowered_at = time.perf_counter()
    lowered.compile()
    return {
        "lower_s": lowered_at - started,
        "compile_s": time.perf_counter() - lowered_at,
        "lowered_chars": len(lowered.as_text()),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--setting", default="multistep")
    p.add_argument("--json", type=Path, required=True)
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    args.overrides += overrides
    jax.config.update("jax_enable_compilation_cache", False)  # every compile a cold one
    preset = default_preset() if args.preset == "auto" else args.preset
    config = configure(preset, args.setting, args.overrides)
    fleets = build_fleets(config)
    trainer = make_train(config, fleets[0], load_vae(config), practice_source(config, fleets[0]))
    key, rng = jax.random.PRNGKey(config.seed), run_keys(config).evaluation
    result = {
        "command": ["experiments/bench_compile.py", *(sys.argv[1:] if argv is None else argv)],
        "device": str(jax.devices()[0]), "config": to_dict(config), "versions": versions(), "programs": {},
    }  # fmt: skip

    def record(name: str, figures: dict) -> None:
        result["programs"][name] = figures
        print(f"{name}: {', '.join(f'{k} {v:.1f}' for k, v in figures.items())}", flush=True)
        write_json(args.json, result)  # after every program: a benchmark cut short keeps what it measured

    record("init", lowered_and_compiled(trainer.init, key, trainer.data))
    state = jax.jit(trainer.init)(key, trainer.data)
    record("chunk", lowered_and_compiled(trainer.chunk, state, trainer.data))
    record("evaluate", lowered_and_compiled(trainer.evaluate, state, fleets[1], rng))
    tasks = evaluation.evaluation_tasks(config, fleets[1].num_designs, rng)
    search = (fleets[1], tasks.design, tasks.launch, tasks.target, config.task.bounds, config.flight, default_search())
    record("best_launch", lowered_and_compiled(oracle.best_launch_episodes, *search, key, static_argnums=(4, 5, 6)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
