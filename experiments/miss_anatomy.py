"""Where the agent's excess over the best launch lies: by target distance, in the tail, by launch.

    python experiments/miss_anatomy.py --preset cpu --setting onestep history=5 ... [--seed 0] \
        [--eval-seeds 1 2 3] [--refine-steps 10 --residual-width 0.25 --fit-steps 3 --fit-prior 10] \
        [--search medium] --json PATH

Trains one seed (``experiments/sweep.py``'s program), evaluates it as ``experiments/results.py``
does (the most complete of ``record.evaluations_of``: the refinement, correction and fit
given) on each ``--eval-seeds``' unseen planes (``evaluation.seed``), and searches the best launch (``ppt.oracle``) for exactly the last throws of those
episodes, the throws with the full history. Pooled over the sets, it writes per episode-level
split the agent's and the best launch's mean miss: by the target's horizontal distance from the
launch, the share of the excess (agent less best launch) the worst episodes hold, and the
episodes the best launch brings within ``REACH`` that the agent misses by more than 1.5 times
that, with both launches' pitch and speed (the agent's read from its flights' first velocity,
the best launch's from the search). A mean over many targets does not say whether an agent is a
little off everywhere or far off somewhere; this does. Shares are of the net excess: where the
agent beats the best launch on some targets, a split's share may pass 1.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import jax
import numpy as np
from record import REACH, evaluations_of, planned
from results import SEARCHES, add_evaluation_options
from sweep import run_sweep

from ppt import oracle
from ppt.config import PRESETS, configure, override, split_overrides, to_dict
from ppt.host import run_keys, stage, unseen_fleet
from ppt.learn import evaluation
from ppt.learn.config import SETTINGS, ConfigError
from ppt.report import write_json
from ppt.versions import versions

RADII = (0.0, 5.0, 7.0, 9.0, np.inf)  # metres: bins of the target's horizontal distance
TAILS = (0.05, 0.1, 0.2, 0.5)  # shares of the episodes, worst first


def launch_pitch_speed(trajectory: np.ndarray) -> np.ndarray:
    """(E, 2) pitch (degrees) and speed (m/s) of flights (E, T, 10) from their first velocity."""
    v = trajectory[:, 0, 3:6]
    speed = np.linalg.norm(v, axis=-1)
    return np.stack([np.degrees(np.arcsin(np.clip(v[:, 2] / np.maximum(speed, 1e-9), -1, 1))), speed], -1)


def anatomy(agent: np.ndarray, best: np.ndarray, radius: np.ndarray, agent_launch, best_launch) -> dict:
    """The splits of the module doc from per-episode misses (E,), target distances (E,) and the
    launches' pitch and speed (E, 2) each."""
    excess = agent - best
    worst = np.sort(excess)[::-1]
    bins = []
    for lo, hi in zip(RADII[:-1], RADII[1:]):
        m = (radius >= lo) & (radius < hi)
        bins.append({
            "radius": [lo, None if np.isinf(hi) else hi], "episodes": int(m.sum()),
            "agent_mean_miss": float(agent[m].mean()) if m.any() else None,
            "best_launch_mean_miss": float(best[m].mean()) if m.any() else None,
            "share_of_excess": float(excess[m].sum() / excess.sum()),
        })  # fmt: skip
    missed = (best <= REACH) & (agent > 1.5 * REACH)

    def median_launch(launch, where):
        return np.median(launch[where], axis=0).tolist() if where.any() else None

    return {
        "episodes": int(agent.size),
        "agent_mean_miss": float(agent.mean()), "best_launch_mean_miss": float(best.mean()),
        "agent_median_miss": float(np.median(agent)), "best_launch_median_miss": float(np.median(best)),
        "by_radius": bins,
        "excess_share_of_worst": {str(q): float(worst[: int(q * worst.size)].sum() / worst.sum()) for q in TAILS},
        "reachable_missed": {
            "share": float(missed.mean()), "share_of_excess": float(excess[missed].sum() / excess.sum()),
            "median_radius": float(np.median(radius[missed])) if missed.any() else None,
            "agent_median_pitch_speed": median_launch(agent_launch, missed),
            "best_launch_median_pitch_speed": median_launch(best_launch, missed),
        },
        "rest": {
            "agent_median_pitch_speed": median_launch(agent_launch, ~missed),
            "best_launch_median_pitch_speed": median_launch(best_launch, ~missed),
        },
    }  # fmt: skip


def last_throws(config, state, search: oracle.SearchConfig) -> dict:
    """The agent's and the best launch's last throws on ``config.evaluation.seed``'s unseen planes."""
    unseen = unseen_fleet(config)
    tasks = evaluation.evaluation_tasks(config, unseen.num_designs, run_keys(config).evaluation)
    rewards, flights, _ = jax.jit(functools.partial(evaluation.evaluation_flights, config=config))(state, unseen, tasks)
    last = jax.tree.map(lambda x: x[-1], (tasks.launch, tasks.target))
    found = jax.jit(oracle.best_launch, static_argnums=(4, 5, 6))(
        unseen, tasks.design, *last, config.task.bounds, config.flight, search, jax.random.PRNGKey(0)
    )
    launch, target = map(np.asarray, last)
    return {
        "agent": -np.asarray(rewards[-1]),
        "best": np.asarray(found.miss),
        "radius": np.linalg.norm((target - launch)[:, :2], axis=-1),
        "agent_launch": launch_pitch_speed(np.asarray(flights.trajectory[-1])),
        "best_launch": np.asarray(found.action)[:, ::2],  # pitch (deg), speed (m/s)
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value, anywhere on the line")
    p.add_argument("--setting", choices=SETTINGS, default="onestep")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[1, 2, 3])
    add_evaluation_options(p)
    p.add_argument("--search", choices=[k for k, v in SEARCHES.items() if v is not None], default="medium")
    p.add_argument("--out", type=Path, help="the run's folder (default runs/anatomy-<time>)")
    p.add_argument("--json", type=Path, required=True)
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    try:
        config = configure(args.preset, args.setting, args.overrides + overrides)
        evaluations = evaluations_of(args.refine_steps, args.residual_width, args.fit_steps, args.fit_prior)
        evaluated = planned(config, list(evaluations.values())[-1] if evaluations else {})
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if config.setting != "onestep":
        print("error: the anatomy reads one-step episodes' last throws (--setting onestep)", file=sys.stderr)
        return 2
    started = time.perf_counter()
    out = args.out or Path("runs") / f"anatomy-{time.strftime('%Y%m%d-%H%M%S')}"
    states, _, train_seconds, _, _ = run_sweep(config, [args.seed], out)
    state = jax.tree.map(lambda x: x[0], states)
    sets = []
    for eval_seed in args.eval_seeds:
        with stage(f"the last throws on the unseen planes of evaluation.seed={eval_seed}, with their best launches"):
            on_set = override(evaluated, [f"evaluation.seed={eval_seed}"])
            sets.append(last_throws(on_set, state, SEARCHES[args.search]))
    pooled = {k: np.concatenate([s[k] for s in sets]) for k in sets[0]}
    result = {
        **anatomy(**pooled),
        "per_set": [{"eval_seed": e, "agent_mean_miss": float(s["agent"].mean()),
                     "best_launch_mean_miss": float(s["best"].mean())} for e, s in zip(args.eval_seeds, sets)],
        "seed": args.seed, "eval_seeds": args.eval_seeds, "search": args.search,
        "train_seconds": train_seconds, "seconds": time.perf_counter() - started,
        "devices": [str(d) for d in jax.devices()], "config": to_dict(evaluated), "versions": versions(),
    }  # fmt: skip
    write_json(args.json, result)
    print(
        f"agent {result['agent_mean_miss']:.3f} m, best launch {result['best_launch_mean_miss']:.3f} m; "
        + "; ".join(
            f"{b['radius'][0]:g}+ m: {b['agent_mean_miss']:.3f} / {b['best_launch_mean_miss']:.3f} m"
            for b in result["by_radius"] if b["episodes"]
        )
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
