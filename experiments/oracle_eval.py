"""The best a grid of launches does on a config's evaluation: a floor for any agent's table.

    python experiments/oracle_eval.py --setting onestep --preset fast [--grid 14 19 13] [key=value ...]

Rebuilds the evaluation's unseen planes and its exact targets (the same seeds as
``ppt.learner``'s ``evaluate``), and for every episode's throw reports the best miss over the grid
(``ppt.oracle``): mean +- std per throw number, the same table layout as an agent's evaluation.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ppt import report, task
from ppt.config import PRESETS, SETTINGS, override, preset
from ppt.oracle import action_grid, best_miss
from ppt.train import build_fleets, default_preset
from ppt.versions import versions


def evaluation_targets(config, designs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Launches and targets (throws, episodes, 3) and each episode's design, as ``evaluate`` draws them."""
    episodes = config.eval_episodes
    design = np.tile(np.arange(designs), episodes // designs)
    launches, targets = [], []
    for key in jax.random.split(jax.random.PRNGKey(config.eval_seed), config.history + 1):
        l_rng, t_rng = jax.random.split(key)
        launches.append(np.asarray(task.sample_launches(l_rng, episodes, config.task)))
        targets.append(np.asarray(task.sample_targets(t_rng, episodes, config.task)))
    return np.stack(launches), np.stack(targets), design


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*")
    p.add_argument("--setting", choices=SETTINGS, default="onestep")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--grid", type=int, nargs=3, default=(14, 19, 13))
    p.add_argument("--json", type=Path)
    args = p.parse_intermixed_args(argv)
    config = override(preset(default_preset() if args.preset == "auto" else args.preset, args.setting), args.overrides)
    _, unseen = build_fleets(config)
    launches, targets, design = evaluation_targets(config, unseen.num_designs)
    if np.ptp(launches[..., 2]) > 0:
        raise SystemExit("the oracle throws from one launch height; this config varies it")
    actions = action_grid(config.task.bounds, tuple(args.grid))
    score = jax.jit(best_miss, static_argnums=(4, 5))
    flat = jnp.asarray(targets.reshape(-1, 3))
    miss = np.asarray(score(unseen, flat, jnp.asarray(launches[0, 0]), actions, config.flight, 1))  # (D, throws*E)
    per_throw = miss.reshape(unseen.num_designs, *targets.shape[:2])[design, :, np.arange(len(design))]
    summary = report.summarize(-per_throw)  # (episodes, throws) rewards
    table = report.evaluation_table(config.setting, config.history, summary, label=f"best of a {args.grid} grid")
    print(table)
    if args.json:
        args.json.write_text(
            json.dumps({"grid": list(args.grid), "summary": summary, "versions": versions()}, indent=2)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
