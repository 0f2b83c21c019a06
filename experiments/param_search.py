"""The parameter-range search as the paper ran it: one SAC agent per design, all in one vmapped program.

    python experiments/param_search.py [--designs 16] [--iterations 1024] [--json PATH] [key=value ...]  # CPU: minutes
    python experiments/param_search.py --preset fast --json docs/param_search_gpu.json   # the paper's 130 x 5,000

The paper (appendix A.3) trained an agent on each of 130 random designs for 5,000 iterations to find
the designs, and the ranges of their parameters, whose agent learns to hit the target; it then
pretrained its VAE on planes from that range. Here the design is the vmapped axis of one program:
a fleet of D designs becomes D one-design fleets (``agent_fleets``), and ``ppt.learn.learner``'s
``init_state``, ``run_chunk`` and ``evaluate`` are vmapped over (agent key, fleet).

Each agent's config is the preset's with ``setting=onestep``, ``designs=1`` and ``history=0``: an
iteration is one throw (stable-baselines3's environment step, a one-step episode), so
``--iterations`` sets ``episodes``; the agent throws only its own plane; and it sees no history,
because the paper's search ran before its VAE existed (the VAE was pretrained on the range it
found) and one plane leaves a history nothing to tell apart (so its VAE is never trained:
``ppt.learn.updates.trains_vae``).

Designs come unfiltered (``design_filter`` is what this search informs) from the report's wing-tip
and winglet z intervals (``REPORT_WING_TIP_Z``, ``REPORT_WINGLET_Z``), the ranges the paper
searched, with the rest of ``DesignRanges`` at its defaults; ``ranges.*`` overrides change them.
Every agent starts from the same key and is scored on the same launches and targets (the run's
evaluation key): common random numbers, so rows differ by their design alone.

Reported per design: its final miss (the trained agent's mean miss on the evaluation's fresh
targets), the best launch's mean miss on exactly those throws (``ppt.oracle``: achievable, so an
upper bound; cheap on a CPU, thorough on a GPU), its parameters (``range_search.design_parameters``)
and whether it is learned (final miss below ``--threshold``); a summary (the fraction learned, the
B z, C z and C z - B z extents of the learned designs, the learned fraction over bins of each),
the wall time with compile apart from training, and the paper's way's cost beside it. The figure
(``--figure``, PNG): final miss and best launch against wing-tip z and winglet z.

``--preset auto`` is ``fast`` with a GPU (130 designs x 5,000 iterations, ``SIZES``) and ``cpu``
without one (16 designs x 1,024 iterations; its numbers are a short version of the study).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from range_search import _spearman, design_parameters  # noqa: E402

from ppt import oracle  # noqa: E402
from ppt.config import PRESETS, configure, default_preset, split_overrides, to_dict  # noqa: E402
from ppt.host import Clock, run_chunks, run_keys, stage, to_host  # noqa: E402
from ppt.learn import evaluation, learner  # noqa: E402
from ppt.learn.config import ConfigError, TrainConfig  # noqa: E402
from ppt.sim.model import Fleet, build_fleet  # noqa: E402
from ppt.sim.plane import REPORT_WING_TIP_Z, REPORT_WINGLET_Z, sample_designs  # noqa: E402
from ppt.versions import versions  # noqa: E402

SEARCHES = {"cheap": oracle.CHEAP, "medium": oracle.MEDIUM, "thorough": oracle.THOROUGH, "none": None}
# Per preset: (designs, iterations, overrides before the command line's). The GPU's agents throw 32
# planes a step with 32 gradient steps, so 5,000 iterations are about 5,000 gradient steps of batch
# 256 each, as the paper's one step per throw gave; the CPU's do the same at 16 a step.
SIZES = {
    "fast": (130, 5000, ["envs=32", "gradient_steps=32", "learning_starts=256", "log_every=8",
                         "evaluation.every=5", "evaluation.episodes=300"]),
    "paper": (130, 5000, ["evaluation.episodes=300"]),  # one plane and one gradient step per throw: slow
    "cpu": (16, 1024, ["envs=16", "gradient_steps=16", "learning_starts=128", "log_every=8",
                       "evaluation.every=2", "evaluation.episodes=48"]),
    "tiny": (3, 8, []),
}  # fmt: skip
PAPER_DESIGNS, PAPER_ITERATIONS = 130, 5000
PAPER_THROWS_PER_SECOND = 37  # issue 12: the paper's stack, rebuilt and timed on 2 CPU cores (26.7 ms a throw)
# The report's two parameters, and how far the winglets stand above the wing tips.
PARAMETERS = ("B z (mean)", "C z (mean)", "C z - B z (mean)")


def agent_config(preset: str, iterations: int, overrides: list[str]) -> TrainConfig:
    """One agent's config: the preset with the search's sizes, then the command line's overrides."""
    fixed = ["setting=onestep", "designs=1", "history=0", "evaluation.designs=1", "design_filter=0",
             f"ranges.wing_tip_z={REPORT_WING_TIP_Z}", f"ranges.winglet_z={REPORT_WINGLET_Z}"]  # fmt: skip
    config = configure(preset, "onestep", [*fixed, *SIZES[preset][2], f"episodes={iterations}", *overrides])
    if config.designs != 1 or config.setting != "onestep" or config.design_filter:
        raise ConfigError("the search trains one agent per design: designs=1, setting=onestep, design_filter=0")
    return config


def agent_fleets(fleet: Fleet) -> tuple[Fleet, Fleet]:
    """A fleet of D designs as D one-design fleets on a leading agent axis, and its ``vmap`` axes:
    per-design leaves (D, ...) become (D, 1, ...), shared ones stay shared (axis None)."""
    axes = fleet.in_axes()
    stacked = jax.tree.map(lambda x, a: x if a is None else x[:, None], fleet, axes, is_leaf=lambda x: x is None)
    return stacked, axes


def programs(config: TrainConfig, axes: Fleet):
    """init (keys (D, 2), fleets) -> states, chunk (states, fleets) -> (states, metrics (D, log_every)),
    evaluate (states, fleets, rng) -> rewards (D, E, 1): the learner's functions vmapped over agents,
    an estimator practising on its agent's own plane."""
    init = jax.vmap(lambda key, fleet: learner.init_state(key, fleet, config, practice=fleet), in_axes=(0, axes))
    chunk = jax.vmap(lambda state, fleet: learner.run_chunk(state, fleet, config, fleet), in_axes=(0, axes))
    evaluate = jax.vmap(functools.partial(evaluation.evaluate, config=config), in_axes=(0, axes, None))
    return jax.jit(init), jax.jit(chunk, donate_argnums=0), jax.jit(evaluate)


class Curve:
    """One agent's log for ``ppt.host.run_chunks``: its mean training miss per chunk and its
    evaluation miss at each evaluation."""

    def __init__(self):
        self.train, self.evaluations = [], []

    def chunk(self, metrics: dict, first_step: int) -> None:
        self.train.append(float(np.nanmean(metrics["miss"])))

    def evaluation(self, rewards: dict, step: int) -> None:
        self.evaluations.append([step, float(-rewards["own"].mean())])


def train_agents(config: TrainConfig, fleet: Fleet, seed: int, clock: Clock, progress: bool = True):
    """Train one agent per design of ``fleet`` (all from key ``seed``) and evaluate each on its own
    plane; returns the final states, rewards (D, E, 1) and each agent's ``Curve``."""
    fleets, axes = agent_fleets(fleet)
    init, chunk, evaluate = programs(config, axes)
    keys = jnp.tile(jax.random.PRNGKey(seed)[None], (fleet.num_designs, 1))
    eval_rng = run_keys(config).evaluation
    with stage(f"compiling {fleet.num_designs} agents' training step and evaluation", progress), clock.phase("compile"):
        states = init(keys, fleets)
        chunk = chunk.lower(states, fleets).compile()
        evaluate = evaluate.lower(states, fleets, eval_rng).compile()
    curves = [Curve() for _ in range(fleet.num_designs)]
    states, rewards = run_chunks(
        config, lambda s: chunk(s, fleets), lambda s: {"own": to_host(evaluate(s, fleets, eval_rng))}, states, 0,
        curves, seeds=fleet.num_designs, progress=progress, clock=clock,
    )  # fmt: skip
    return states, rewards["own"], curves


def best_launch_misses(config: TrainConfig, fleet: Fleet, search: oracle.SearchConfig, seed: int = 0) -> np.ndarray:
    """(D, E) the best launch's miss on each design's evaluation throws: the launches and targets
    that ``evaluation.evaluate`` draws for a one-design fleet, the same for every design."""
    tasks = evaluation.evaluation_tasks(config, 1, run_keys(config).evaluation)  # design (E,) zeros, (1, E, 3)
    D, E = fleet.num_designs, tasks.design.shape[0]
    found = jax.jit(oracle.best_launch_episodes, static_argnums=(4, 5, 6))(
        fleet, jnp.repeat(jnp.arange(D, dtype=jnp.int32), E), jnp.tile(tasks.launch, (1, D, 1)),
        jnp.tile(tasks.target, (1, D, 1)), config.task.bounds, config.flight, search, jax.random.PRNGKey(seed),
    )  # fmt: skip
    return np.asarray(found.miss).reshape(D, E)


def extent(values: np.ndarray) -> list[float] | None:
    return [float(values.min()), float(values.max())] if values.size else None


def summarize(params: dict[str, np.ndarray], final: np.ndarray, best: np.ndarray | None, threshold: float,
              bins: int) -> dict:  # fmt: skip
    """The fraction learned, where the learned designs lie in each parameter, the learned fraction
    over ``bins`` equal bins of each, and rank correlations of the final miss with each."""
    learned = final < threshold
    by_parameter = {}
    for name in PARAMETERS:
        v = params[name]
        edges = np.linspace(v.min(), v.max() + 1e-9, bins + 1)
        cell = np.clip(np.digitize(v, edges) - 1, 0, bins - 1)
        by_parameter[name] = {
            "learned": extent(v[learned]), "not_learned": extent(v[~learned]),
            "spearman_final_miss": _spearman(v, final) if len(v) > 2 else None,
            "bins": [{"low": float(edges[i]), "high": float(edges[i + 1]), "designs": int((cell == i).sum()),
                      "learned_fraction": float(learned[cell == i].mean()) if (cell == i).any() else None}
                     for i in range(bins)],
        }  # fmt: skip
    summary = {
        "threshold": threshold, "designs": int(final.size), "learned": int(learned.sum()),
        "fraction_learned": float(learned.mean()), "median_final_miss": float(np.median(final)),
        "by_parameter": by_parameter,
    }  # fmt: skip
    if best is not None:
        summary["median_best_launch_miss"] = float(np.median(best))
        summary["fraction_best_launch_below_threshold"] = float(np.mean(best < threshold))
        summary["median_gap"] = float(np.median(final - best))  # what the agent left on the table
    return summary


def plot(params: dict[str, np.ndarray], final: np.ndarray, best: np.ndarray | None, threshold: float,
         path: Path) -> None:  # fmt: skip
    """Final miss (and the best launch) over wing-tip z x winglet z, colour = miss, learned designs ringed."""
    b, c = params["B z (mean)"] * 1000, params["C z (mean)"] * 1000
    panels = [("trained agent's final miss", final)]
    if best is not None:
        panels.append(("best launch on the same throws", best))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.2), squeeze=False)
    top = max(1.0, 2 * threshold)  # metres: the learned and the nearly learned apart, the rest darkest
    for ax, (title, miss) in zip(axes[0], panels):
        dots = ax.scatter(b, c, c=miss, cmap="viridis_r", vmin=0, vmax=top, s=40, edgecolors="none")
        ringed = miss < threshold
        ax.scatter(b[ringed], c[ringed], facecolors="none", edgecolors="r", s=90, lw=1,
                   label=f"miss < {threshold:g} m")  # fmt: skip
        lo, hi = min(b.min(), c.min()), max(b.max(), c.max())
        ax.plot([lo, hi], [lo, hi], color="grey", lw=0.8, ls="--", label="winglet level with wing tip")
        ax.set(xlabel="wing-tip z, B (mm)", ylabel="winglet z, C (mm)", title=title)
        ax.set_xlim(b.min() - 0.5, b.max() + 0.5)
        ax.set_ylim(c.min() - 0.5, c.max() + 0.5)
        ax.legend(loc="lower right", fontsize=7)
        fig.colorbar(dots, ax=ax, label="mean miss (m)", extend="max")
    fig.suptitle(f"{final.size} designs, one agent each")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def winglet_table(result: dict, edges_mm: list[float]) -> str:
    """Markdown: the designs of a written ``result`` binned by winglet height above the wing tips
    (``C z - B z (mean)``, bins [low, high) in mm), each bin's learned count and median misses."""
    rows = result["per_design"]
    lift = np.array([r["C z - B z (mean)"] for r in rows]) * 1000
    final = np.array([r["final_miss"] for r in rows])
    best = np.array([np.nan if r["best_launch_miss"] is None else r["best_launch_miss"] for r in rows])
    learned = np.array([r["learned"] for r in rows])
    lines = ["| winglet z - wing-tip z | designs | learned | median final miss (m) | median best launch (m) |",
             "| --- | ---: | ---: | ---: | ---: |"]  # fmt: skip
    cells = [(f"{lo:+g} to {hi:+g} mm", (lift >= lo) & (lift < hi)) for lo, hi in zip(edges_mm, edges_mm[1:])]
    for name, sel in [*cells, ("all", np.ones_like(learned))]:
        if sel.any():
            lines.append(f"| {name} | {sel.sum()} | {learned[sel].sum()} | {np.median(final[sel]):.3f} | "
                         f"{np.median(best[sel]):.3f} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value of every agent (ppt.train's keys)")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto", help="auto: fast with a GPU, else cpu")
    p.add_argument("--designs", type=int, help="agents, one per design (default: the preset's, SIZES)")
    p.add_argument("--iterations", type=int, help="throws per agent (episodes; default: the preset's)")
    p.add_argument("--threshold", type=float, default=0.3, help="final miss (m) below which a design is learned")
    p.add_argument("--search", choices=("auto", *SEARCHES), default="auto", help="auto: thorough on a GPU, else cheap")
    p.add_argument("--seed", type=int, default=0, help="every agent's key (PRNGKey(seed))")
    p.add_argument("--bins", type=int, default=4, help="bins per parameter in the summary")
    p.add_argument("--out", type=Path, help="the default folder of the JSON and the figure (runs/param-search-<time>)")
    p.add_argument("--json", type=Path, help="write the results here (default OUT/param_search.json)")
    p.add_argument("--figure", type=Path, help="the figure's path (default OUT/param_search.png)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--table", type=Path, help="print the markdown table of a written JSON by winglet height, and exit")
    p.add_argument(
        "--edges", type=float, nargs="+", default=[-20, -2, 0, 2, 5, 8, 11, 14, 20], help="--table's bins (mm)"
    )
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    if args.table:
        print(winglet_table(json.loads(args.table.read_text()), args.edges))
        return 0
    preset = default_preset() if args.preset == "auto" else args.preset
    designs_count = args.designs or SIZES[preset][0]
    iterations = args.iterations or SIZES[preset][1]
    try:
        config = agent_config(preset, iterations, args.overrides + overrides)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    search_name = ("thorough" if jax.default_backend() == "gpu" else "cheap") if args.search == "auto" else args.search
    out = args.out or Path("runs") / f"param-search-{time.strftime('%Y%m%d-%H%M%S')}"
    path, figure = args.json or out / "param_search.json", args.figure or out / "param_search.png"
    progress = not args.no_progress
    clock, started = Clock(), time.perf_counter()

    with stage(f"building the MuJoCo models of {designs_count} designs", progress), clock.phase("designs"):
        designs = sample_designs(run_keys(config).train_designs, designs_count, config.ranges)
        fleet = build_fleet(designs)
    _, rewards, curves = train_agents(config, fleet, args.seed, clock, progress)
    final = -rewards[..., -1].mean(axis=1)  # (D,)
    best = None
    if SEARCHES[search_name] is not None:
        message = f"searching the best launch ({search_name}) of every evaluation throw"
        with stage(message, progress), clock.phase("best_launch"):
            best = best_launch_misses(config, fleet, SEARCHES[search_name]).mean(axis=1)
    seconds = time.perf_counter() - started

    params = {k: np.asarray(v) for k, v in design_parameters(np.asarray(designs.vertices)).items()}
    summary = summarize(params, final, best, args.threshold, args.bins)
    throws = designs_count * config.throws
    paper = PAPER_DESIGNS * PAPER_ITERATIONS / PAPER_THROWS_PER_SECOND
    result = {
        "command": ["experiments/param_search.py", *(sys.argv[1:] if argv is None else argv)],
        "preset": preset, "designs": designs_count, "iterations": iterations,
        "throws_per_agent": config.throws, "gradient_steps_per_agent": config.steps * config.gradient_steps,
        "seed": args.seed, "search": search_name,
        "search_config": dataclasses.asdict(SEARCHES[search_name]) if SEARCHES[search_name] else None,
        "device": {"platform": jax.default_backend(), "kind": jax.devices()[0].device_kind,
                   "count": jax.device_count(), "name": str(jax.devices()[0])},
        "seconds": {"total": seconds, **clock.seconds},
        "throws_per_second": throws / clock.seconds["train"],
        "paper_way": {
            "runs": PAPER_DESIGNS, "iterations": PAPER_ITERATIONS, "throws_per_second": PAPER_THROWS_PER_SECOND,
            "seconds": paper, "this_size_seconds": throws / PAPER_THROWS_PER_SECOND,
        },
        "summary": summary,
        "per_design": [
            {"design": i, "final_miss": float(final[i]), "best_launch_miss": None if best is None else float(best[i]),
             "learned": bool(final[i] < args.threshold), "train_miss_by_chunk": curves[i].train,
             "eval_miss_by_step": curves[i].evaluations, "vertices": np.asarray(designs.vertices[i]).tolist(),
             **{k: float(v[i]) for k, v in params.items()}}
            for i in range(designs_count)
        ],
        "config": to_dict(config), "versions": versions(),
    }  # fmt: skip
    for target in (path, figure):
        target.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    plot(params, final, best, args.threshold, figure)

    print("design | B z (mm) | C z (mm) | C z - B z (mm) | final miss (m) | best launch (m) | learned")
    for row in result["per_design"]:
        best_text = "-" if row["best_launch_miss"] is None else f"{row['best_launch_miss']:.3f}"
        print(f"{row['design']:6d} | {row['B z (mean)'] * 1000:8.1f} | {row['C z (mean)'] * 1000:8.1f} | "
              f"{row['C z - B z (mean)'] * 1000:14.1f} | {row['final_miss']:14.3f} | {best_text:>15} | {row['learned']}")  # fmt: skip
    print(f"learned (final miss < {args.threshold:g} m): {summary['learned']}/{designs_count}; "
          + "; ".join(f"{k} of learned designs: {np.round(np.asarray(v['learned']) * 1000, 1).tolist()} mm"
                      for k, v in summary["by_parameter"].items() if v["learned"]))  # fmt: skip
    s = result["seconds"]
    print(f"{designs_count} agents x {config.throws} throws on {result['device']['kind']}: {s['total']:.0f} s in all, "
          f"compile {s['compile']:.0f} s, training {s['train']:.0f} s ({result['throws_per_second']:.0f} throws/s)")  # fmt: skip
    print(f"the paper's way: {PAPER_DESIGNS} separate runs x {PAPER_ITERATIONS} iterations at "
          f"{PAPER_THROWS_PER_SECOND} throws/s = {paper:.0f} s = {paper / 3600:.1f} h "
          f"(this run's size: {throws / PAPER_THROWS_PER_SECOND:.0f} s)")  # fmt: skip
    print(f"results in {path}, figure {figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
