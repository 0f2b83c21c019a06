"""What the main job compiles, program by program: tracing and lowering apart from XLA's compile.

    python experiments/bench_compile.py --json docs/bench/compile_cpu.json            # the preset of this machine
    python experiments/bench_compile.py --preset fast designs=40 --json compile.json  # the GPU's programs, smaller stores

The programs of ``python -m ppt.train``: the initial state (with the estimator's pretraining),
the training chunk, the evaluation and the final best-launch search (``ppt.host.default_search``),
each lowered and compiled once with the persistent compilation cache off, so every figure is a cold
compile. Per program: seconds to lower (trace to StableHLO), seconds to compile, and the size of the
lowered text (a program that embeds arrays as constants grows with them). ``--together`` compiles
the first three side by side, a thread each, as ``ppt.train`` does before training beside an
accelerator (``ppt.host.compile_together``), then the best launch alone. Run each mode in a
process of its own: XLA keeps what it learned of a kernel's speed between the compiles of one
process. Config overrides size the stores: the programs' shapes follow ``designs`` and
``estimator.designs``, their structure does not.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

from ppt import oracle
from ppt.config import PRESETS, configure, default_preset, split_overrides, to_dict
from ppt.host import build_fleets, compile_together, default_search, load_vae, practice_source, run_keys
from ppt.learn import evaluation
from ppt.learn.learner import make_train
from ppt.report import write_json
from ppt.versions import versions


def lowered(fn, *args, static_argnums=()) -> tuple[jax.stages.Lowered, dict]:
    """``jax.jit(fn)`` lowered on ``args``, with the seconds it took and the lowered text's length."""
    started = time.perf_counter()
    program = jax.jit(fn, static_argnums=static_argnums).lower(*args)
    return program, {"lower_s": time.perf_counter() - started, "lowered_chars": len(program.as_text())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--setting", default="multistep")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--together", action="store_true", help="compile the programs side by side (compile_together)")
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

    like = jax.eval_shape(trainer.init, key, trainer.data)
    tasks = evaluation.evaluation_tasks(config, fleets[1].num_designs, rng)
    search = (fleets[1], tasks.design, tasks.launch, tasks.target, config.task.bounds, config.flight, default_search())
    programs = {
        "init": lowered(trainer.init, key, trainer.data),
        "chunk": lowered(trainer.chunk, like, trainer.data),
        "evaluate": lowered(trainer.evaluate, like, fleets[1], rng),
        "best_launch": lowered(oracle.best_launch_episodes, *search, key, static_argnums=(4, 5, 6)),
    }
    for name, (_, figures) in programs.items():
        result["programs"][name] = figures
        print(f"{name}: lowered in {figures['lower_s']:.1f} s, {figures['lowered_chars']} characters", flush=True)
    alone = list(programs)
    if args.together:  # as ppt.train compiles them before training: side by side, a thread each
        together, alone = alone[:3], alone[3:]
        started = time.perf_counter()
        compile_together({name: programs[name][0] for name in together}, threads=len(together))
        result["together"] = {"programs": together, "compile_s": time.perf_counter() - started}
        print(f"{', '.join(together)}: compiled together in {result['together']['compile_s']:.1f} s", flush=True)
    for name in alone:
        program, figures = programs[name]
        started = time.perf_counter()
        program.compile()
        figures["compile_s"] = time.perf_counter() - started
        print(f"{name}: compiled in {figures['compile_s']:.1f} s", flush=True)
        write_json(args.json, result)  # after every program: a benchmark cut short keeps what it measured
    write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
