"""The best launch on a config's evaluation: the miss an agent could achieve on the same throws.

    python experiments/oracle_eval.py --setting onestep --preset fast [--search thorough] [--json PATH] [key=value ...]

Rebuilds the evaluation's planes and its exact launches and targets (``ppt.learn.evaluation.evaluation_tasks``
with the run's evaluation key, as training's ``evaluate`` draws them) and searches the best launch
of every throw (``ppt.oracle.best_launch``: grid, CEM, gradient steps, scored like the reward). The
result is achievable, so it bounds the best miss from above; it is no floor for an agent, which
may do better only where the search fell short. Prints the per-throw table beside the paper's and
writes a JSON artefact (``--json``): the per-throw mean best-launch miss, the fraction of targets
within 0.10 m, each search stage's means, and the versions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from ppt import report
from ppt.config import PRESETS, default_preset, override, preset
from ppt.host import build_fleets, default_search, evaluation_best_launch, run_keys
from ppt.learn.config import SETTINGS
from ppt.oracle import CHEAP, MEDIUM, THOROUGH
from ppt.versions import versions

SEARCHES = {"cheap": CHEAP, "medium": MEDIUM, "thorough": THOROUGH}
WITHIN = 0.10  # metres


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*")
    p.add_argument("--setting", choices=SETTINGS, default="onestep")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--split", choices=("unseen", "train"), default="unseen", help="which planes to evaluate")
    p.add_argument("--search", choices=("auto", *SEARCHES), default="auto", help="auto: thorough on a GPU")
    p.add_argument("--seed", type=int, default=0, help="the search's (CEM's) seed")
    p.add_argument("--json", type=Path)
    args = p.parse_intermixed_args(argv)
    config = override(preset(default_preset() if args.preset == "auto" else args.preset, args.setting), args.overrides)
    search = default_search() if args.search == "auto" else SEARCHES[args.search]
    search_name = next(name for name, value in SEARCHES.items() if value == search)
    train, unseen = build_fleets(config, progress=True)
    fleet = unseen if args.split == "unseen" else train
    started = time.perf_counter()
    found = evaluation_best_launch(config, fleet, run_keys(config).evaluation, search, args.seed)
    miss = np.asarray(found.miss).T  # (E, T)
    seconds = time.perf_counter() - started
    summary = report.summarize(-miss)  # rewards, as the agent's evaluation reports them
    print(report.evaluation_table(config.setting, config.history, summary, label=f"best launch ({search_name})"))
    stage = lambda x: np.asarray(x).mean(axis=1).tolist()  # noqa: E731
    result = {
        "setting": config.setting, "preset": args.preset, "split": args.split, "search": search_name,
        "search_config": dataclasses.asdict(search), "episodes": miss.shape[0], "throws": miss.shape[1],
        "mean_best_launch_miss": stage(found.miss), "mean_grid_miss": stage(found.grid_miss),
        "mean_cem_miss": stage(found.cem_miss), "fraction_within_0.10m": float(np.mean(miss < WITHIN)),
        "seconds": seconds, "device": str(jax.devices()[0]), "versions": versions(),
    }  # fmt: skip
    print(json.dumps({k: v for k, v in result.items() if k != "versions"}, indent=2))
    if args.json:
        report.write_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
