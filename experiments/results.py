"""The results table: several training seeds, several sets of unseen planes, beside the best launch.

    python experiments/results.py --name onestep_n5 --setting onestep --seeds 0 1 2 --eval-seeds 1 2 3 \
        history=5 [--preset P] [--search thorough] [--summary docs/results_summary.json] [--json PATH]

Trains the seeds together (``experiments/sweep.py``'s program), then evaluates every seed's final
agent on each ``eval_seed``'s unseen planes and targets (``ppt.learn.evaluation.evaluation_tasks``), and
searches the best launch for exactly those planes, launch points and targets (``ppt.oracle``), so
what the planes allow and what the agent learned are told apart. The best launch is an achievable
miss: it bounds the optimum from above (a finer search can only do better); it is not a floor for
the agent, which may beat it.

``--json`` gets everything (per evaluation set and throw: the agent's mean miss pooled over the
training seeds, each seed's mean, the best launch's mean miss, the fraction of targets the best
launch brings within 0.10 m; the config, versions, device and wall times). ``--summary`` merges
``{eval_seeds, agent_mean_miss, best_launch_mean_miss}`` under ``--name`` into a summary file:
one number per evaluation set (the last throw, the one with the full history) for one-step runs,
one list per throw for multistep ones; with the seeds, search, devices, commit and the config's
main choices. ``--from-json PATH --summary FILE`` merges an earlier run's ``--json`` the same way; with several
paths (runs of one command on different ``--eval-seeds``, e.g. one cut short and one for the rest)
it joins their sets first (``join_results``), and ``--json`` writes the joined result.
``--best-launch-cache DIR`` lets runs that differ only in their training search each set once.
``--refine-steps``, ``--residual-width``, ``--fit-steps``, ``--fit-prior`` (``evaluations_of``) score
the most complete of those evaluations as the agent's launches, the policy's mode beside them
(``mode_sets``); the JSON is rewritten after every set, so a run cut short keeps the sets it finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
import functools
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from sweep import run_sweep

from ppt import oracle
from ppt.config import PRESETS, configure, preset, split_overrides, to_dict
from ppt.host import best_launch_misses, run_keys, stage, unseen_fleet
from ppt.learn import evaluation
from ppt.learn.config import SETTINGS, ConfigError, TrainConfig
from ppt.report import write_json
from ppt.sim.model import Fleet
from ppt.versions import versions

SEARCHES = {"cheap": oracle.CHEAP, "medium": oracle.MEDIUM, "thorough": oracle.THOROUGH, "none": None}
# Rough rates (throws per second, the seeds together) for the plan printed before a run starts: a
# 2-core CPU's training (docs/results/cpu_onestep: 36,864 throws in 471 to 1,053 s) and best-launch
# search (ppt.oracle.CHEAP: about 12,500 throws in 115 to 171 s); one H200's training
# (docs/results/gpu_h200_d1000: 270,000 multistep throws in 123 to 185 s) and search (a medium
# search's 126,000 throws per set in about a minute).
RATES = {"cpu": {"train": (35, 80), "search": (70, 110)}, "gpu": {"train": (1500, 2200), "search": (2000, 2000)}}


def search_throws(config: TrainConfig, search: oracle.SearchConfig | None) -> int:
    """About how many throws ``search`` simulates for one evaluation set: its grid on every unseen
    plane, its CEM samples for every pair of an episode's throw and target, and a forward-mode
    gradient step as about three throws."""
    if search is None:
        return 0
    pairs = config.eval_episodes * config.episode_throws
    grid = search.grid[0] * search.grid[1] * search.grid[2]
    return config.eval_designs * grid + pairs * (search.population * search.iterations + 3 * search.gradient_steps)


def _span(count: int, rates: tuple[float, float]) -> str:
    """``count`` throws at ``rates`` (slow, fast) as a span of time in one unit: "8 to 18 min"."""
    low, high = count / rates[1], count / rates[0]
    unit, size = ("s", 1) if high < 90 else ("min", 60) if high < 5400 else ("h", 3600)
    digits = 1 if unit == "h" else 0
    low_text, high_text = f"{low / size:.{digits}f}", f"{high / size:.{digits}f}"
    return f"{high_text} {unit}" if low_text == high_text else f"{low_text} to {high_text} {unit}"


def plan(config: TrainConfig, seeds: list[int], eval_seeds: list[int], search: str, backend: str) -> str:
    """What a run of this script will do, and roughly how long it takes on ``backend`` (``RATES``)."""
    train, searched = len(seeds) * config.throws, len(eval_seeds) * search_throws(config, SEARCHES[search])
    rates = RATES.get(backend, RATES["cpu"])
    text = (
        f"results: training {len(seeds)} seeds x {config.throws:,} throws ({train:,}; {config.setting}) on {backend}, "
        f"then on each of {len(eval_seeds)} sets of {config.eval_designs} unseen planes the agents' evaluation"
    )
    if searched:
        text += f" and a {search} best-launch search (about {searched // len(eval_seeds):,} throws a set)"
    text += f"; roughly {_span(train, rates['train'])} of training"
    if searched:
        text += f" and {_span(searched, rates['search'])} of searching"
    machine = "a 2-core CPU" if backend == "cpu" else "one H200"
    text += f" at the rates of {machine} (results.py's RATES)"
    if backend == "cpu" and search in ("medium", "thorough"):
        cheap = len(eval_seeds) * search_throws(config, SEARCHES["cheap"])
        text += f"; --search cheap searches in about {_span(cheap, rates['search'])}"
    return text


def estimates_program(config: TrainConfig):
    """The jitted ``ppt.learn.evaluation.evaluate_estimates`` of stacked seeds' states: per seed, the
    rewards (E, T) and the design estimate's squared errors (E, T) of one set of flights."""
    return jax.jit(jax.vmap(functools.partial(evaluation.evaluate_estimates, config=config), in_axes=(0, None, None)))


REACH = 0.1  # metres: a target the best launch comes this close to counts as reachable


def evaluation_set(
    config: TrainConfig,
    states,
    search: oracle.SearchConfig | None,
    cache: Path | None = None,
    unseen: Fleet | None = None,
) -> dict:
    """The agents' and the best launch's misses (metres) on the unseen planes of ``config.eval_seed``
    (without ``search``, the agents' alone: for quick comparisons of training settings), the search
    shared through ``cache`` with other runs on the same episodes (``ppt.host.best_launch_misses``);
    ``unseen``: those planes' fleet, where the caller evaluates them more than once."""
    unseen = unseen_fleet(config) if unseen is None else unseen
    rng = run_keys(config).evaluation
    if config.estimates:  # the misses and the estimate's errors from the same flights
        rewards, errors = estimates_program(config)(states, unseen, rng)
    else:
        rewards = jax.jit(jax.vmap(functools.partial(evaluation.evaluate, config=config), in_axes=(0, None, None)))(
            states, unseen, rng
        )
    miss = -np.asarray(rewards)  # (seeds, E, T)
    agent = {
        "eval_seed": config.eval_seed,
        "agent_mean_miss": miss.mean(axis=(0, 1)).tolist(),  # per throw, pooled over seeds and episodes
        "agent_seed_means": miss.mean(axis=1).tolist(),  # (seeds, T)
        "agent_std": miss.reshape(-1, miss.shape[-1]).std(axis=0).tolist(),
        f"agent_within_{REACH}": (miss <= REACH).mean(axis=(0, 1)).tolist(),
    }
    if config.estimates:
        agent["estimate_error"] = np.asarray(errors).mean(axis=(0, 1)).tolist()  # per throw, pooled
    if search is None:
        return agent
    best = best_launch_misses(config, unseen, rng, search, cache)  # (E, T), like the agent's
    return {
        **agent,
        "best_launch_mean_miss": best.mean(axis=0).tolist(),
        f"best_launch_within_{REACH}": (best <= REACH).mean(axis=0).tolist(),
        **reach_split(miss, best),
    }


def evaluations_of(refine_steps: int = 0, residual_width: float = 0.0, fit_steps: int = 0, fit_prior: float = 1.0):
    """The evaluations of the same agents beside the policy's mode, by name, each the config
    changes it makes: ``refined`` (``TrainConfig.refine_steps``, ``critic=miss``), with
    ``residual_width`` also ``refined_residual`` (corrected by each episode's previous throws,
    ``TrainConfig.residual_width``), with ``fit_steps`` also ``fitted`` (the refined and corrected
    launches of states whose plane was fitted to those throws, ``TrainConfig.fit_steps``); the last
    is the most complete. A correction or fit without refinement is a ConfigError."""
    if (residual_width or fit_steps) and not refine_steps:
        raise ConfigError("--residual-width and --fit-steps evaluate refined launches: they need --refine-steps")
    if not refine_steps:
        return {}
    evaluations = {"refined": {"refine_steps": refine_steps}}
    if residual_width:
        evaluations["refined_residual"] = {"refine_steps": refine_steps, "residual_width": residual_width}
    if fit_steps:
        evaluations["fitted"] = {
            "refine_steps": refine_steps, "residual_width": residual_width, "fit_steps": fit_steps, "fit_prior": fit_prior
        }  # fmt: skip
    return evaluations


def add_evaluation_options(p: argparse.ArgumentParser) -> None:
    """The options of ``evaluations_of``: which evaluations of the trained agents to run."""
    p.add_argument(
        "--refine-steps",
        type=int,
        default=0,
        help="critic=miss: evaluate launches refined on the critics by this many steps",
    )
    p.add_argument(
        "--residual-width",
        type=float,
        default=0.0,
        help="with --refine-steps: the refinements corrected by each episode's previous throws, of this width",
    )
    p.add_argument(
        "--fit-steps",
        type=int,
        default=0,
        help="with --refine-steps: those launches on states whose plane is fitted to the previous throws in this many steps",
    )
    p.add_argument("--fit-prior", type=float, default=1.0, help="with --fit-steps: the fit's prior weight")


def reach_split(miss: np.ndarray, best: np.ndarray, reach: float = REACH) -> dict:
    """Per throw, the agent's misses (seeds, E, T) and the best launch's (E, T) on the episodes
    whose best launch comes within ``reach`` metres (the targets its plane can be seen to reach)
    and on the rest: an agent that misses targets no launch reaches is told apart from one that
    misses reachable ones. A split with no episode is None."""
    reachable = best <= reach  # (E, T)

    def mean_where(x, where):  # (..., E, T), (E, T) -> (T,), None where no episode
        where = np.broadcast_to(where, x.shape).reshape(-1, x.shape[-1])
        total, count = np.sum(x.reshape(where.shape) * where, axis=0), np.sum(where, axis=0)
        return [float(t / c) if c else None for t, c in zip(total, count)]

    return {
        "reachable_share": reachable.mean(axis=0).tolist(),
        "agent_mean_miss_reachable": mean_where(miss, reachable),
        "best_launch_mean_miss_reachable": mean_where(best, reachable),
        "agent_mean_miss_unreachable": mean_where(miss, ~reachable),
        "best_launch_mean_miss_unreachable": mean_where(best, ~reachable),
    }


RUN_KEYS = ("history", "seed", "eval_seed")  # what a row of the results sets by itself, not a change to the learner


def flat_keys(values: dict, prefix: str = "") -> dict:
    """The dotted keys of a nested config dict and their values."""
    out = {}
    for k, v in values.items():
        out.update(flat_keys(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def preset_overrides(config: dict) -> tuple[str, list[str]]:
    """The preset closest to a run's recorded config and the ``key=value`` changes the run made to it
    beyond ``RUN_KEYS``, read from the config itself rather than from what the run was asked: a row
    whose list is empty ran a preset's defaults. Keys that one side lacks (added or removed since) do not count."""
    flat = flat_keys(config)
    best: tuple[str, list[str]] | None = None
    for name in PRESETS:
        base = flat_keys(to_dict(preset(name, config["setting"])))
        changed = [f"{k}={flat[k]}" for k in flat if k in base and flat[k] != base[k] and k not in RUN_KEYS]
        if best is None or len(changed) < len(best[1]):
            best = (name, changed)
    return best


def summary_entry(result: dict, source: Path | None) -> dict:
    """A results JSON's summary: per evaluation set, the agent's and the best launch's mean miss
    (the last throw for one-step, every throw for multistep), with what produced them."""
    if result["search"] == "none":
        raise ValueError("it was run with --search none: no best launch to summarize")
    config, sets = result["config"], result["sets"]
    pick = (lambda v: v) if config["setting"] == "multistep" else (lambda v: v[-1])  # the full history
    name, overrides = preset_overrides(config)
    return {
        "eval_seeds": [s["eval_seed"] for s in sets],
        "agent_mean_miss": [pick(s["agent_mean_miss"]) for s in sets],
        "best_launch_mean_miss": [pick(s["best_launch_mean_miss"]) for s in sets],
        "source": str(source) if source else None,
        "training_seeds": result["seeds"], "search": result["search"], "devices": result["devices"],
        "commit": result["versions"]["commit"],
        "config": {k: config.get(k) for k in ("setting", "history", "identity", "designs", "design_filter", "gradient_steps", "relabel", "critic", "action_frame", "bank_share")},
        "evaluation": result.get("evaluation", {}),
        "preset": name, "overrides": overrides,
    }  # fmt: skip


SAME_RUN = ("seeds", "search", "config", "devices")  # fields that runs joined into one result must share


def run_identity(result: dict) -> tuple:
    """What makes runs one command's: ``SAME_RUN``, the evaluation, the commit, whether the mode was scored."""
    same = {k: result.get(k) for k in SAME_RUN}
    return same, result.get("evaluation") or {}, result["versions"]["commit"], "mode_sets" in result


def join_results(results: list[dict]) -> dict:
    """One result from runs of the same command on different ``--eval-seeds``: a run cut short
    completed by another. They must share ``run_identity``, and a set that two runs both
    evaluated must be the same to the last digit (so they trained the same agents). The first
    run's record, every run's sets by evaluation seed, and each run's name, sets and times under
    ``joined_runs``."""
    first, sets, modes = results[0], {}, {}
    for r in results:
        if run_identity(r) != run_identity(first):
            raise ValueError("the runs differ in commit, config, seeds, search, evaluation or devices: not one command")
        for s, mode in zip(r["sets"], r.get("mode_sets") or [None] * len(r["sets"])):
            seed = s["eval_seed"]
            if seed in sets and (sets[seed], modes[seed]) != (s, mode):
                raise ValueError(f"the runs disagree on eval_seed {seed}: they did not train the same agents")
            sets[seed], modes[seed] = s, mode
    runs = [{"name": r.get("name"), "eval_seeds": [s["eval_seed"] for s in r["sets"]],
             **{k: r.get(k) for k in ("train_seconds", "seconds")}} for r in results]  # fmt: skip
    joined = {k: v for k, v in first.items() if k not in ("train_seconds", "seconds")}
    joined.update(sets=[sets[k] for k in sorted(sets)], joined_runs=runs)
    if "mode_sets" in first:
        joined["mode_sets"] = [modes[k] for k in sorted(modes)]
    return joined


def merge_summary(path: Path, name: str, entry: dict) -> None:
    """``entry`` under ``name`` in the summary file ``path``, the other names kept."""
    path.touch()
    with open(path, "r+") as f:  # several runs may share one summary: one writer at a time
        fcntl.flock(f, fcntl.LOCK_EX)
        text = f.read()
        summary = json.loads(text) if text.strip() else {}
        summary[name] = entry
        f.seek(0)
        f.truncate()
        f.write(json.dumps(summary, indent=2))


def print_set(s: dict, mode: dict | None = None) -> None:
    """One set's line: the agent's and the best launch's miss per throw (and the policy's mode's)."""
    print(
        f"eval_seed {s['eval_seed']}: agent {np.round(s['agent_mean_miss'], 3).tolist()} m, "
        f"best launch {np.round(s.get('best_launch_mean_miss', []), 3).tolist()} m (per throw)"
    )
    if mode is not None:
        print(f"  the policy's mode, unrefined: {np.round(mode['agent_mean_miss'], 3).tolist()} m")
    if "reachable_share" in s:  # the last throw on the targets its best launch comes within REACH of
        share, agent, best = (
            s[k][-1] for k in ("reachable_share", "agent_mean_miss_reachable", "best_launch_mean_miss_reachable")
        )
        if share:
            print(
                f"  last throw, the {share:.0%} of targets within {REACH} m of a launch: agent {agent:.3f} m, best launch {best:.3f} m"
            )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value, anywhere on the line")
    p.add_argument("--name", required=True, help="the result's key in the summary (e.g. onestep_n5)")
    p.add_argument("--setting", choices=SETTINGS, default="multistep")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--search", choices=list(SEARCHES), default="thorough")
    p.add_argument("--out", type=Path, help="the sweep's folder (default runs/results-<name>-<time>)")
    p.add_argument("--json", type=Path, help="write everything here")
    p.add_argument(
        "--best-launch-cache", type=Path, help="share the best-launch searches with other runs through this folder"
    )
    p.add_argument("--summary", type=Path, help="merge the summary under --name into this JSON file")
    p.add_argument(
        "--from-json",
        type=Path,
        nargs="+",
        help="train nothing: merge the summary of this earlier --json (several: runs of one command on other sets, joined) with --summary",
    )
    add_evaluation_options(p)
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    if args.from_json:
        if not args.summary:
            p.error("--from-json needs --summary")
        if len(args.from_json) > 1 and not args.json:
            p.error("--from-json with several runs needs --json for the joined result the summary names")
        try:
            result = join_results([json.loads(path.read_text()) for path in args.from_json])
            entry = summary_entry(result, args.json or args.from_json[0])
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            print(
                f"error: {' '.join(map(str, args.from_json))} are not results JSONs of one run ({err})", file=sys.stderr
            )
            return 2
        if args.json:  # the joined result
            write_json(args.json, result)
        merge_summary(args.summary, args.name, entry)
        return 0
    try:
        config = configure(args.preset, args.setting, args.overrides + overrides)
        evaluations = evaluations_of(args.refine_steps, args.residual_width, args.fit_steps, args.fit_prior)
        evaluation = list(evaluations.values())[-1] if evaluations else {}  # the most complete
        evaluated = dataclasses.replace(config, **evaluation)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(plan(config, args.seeds, args.eval_seeds, args.search, jax.default_backend()), flush=True)
    out = args.out or Path("runs") / f"results-{args.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    states, _, train_seconds, mesh = run_sweep(config, args.seeds, out)
    result = {
        "name": args.name, "seeds": args.seeds, "sets": [], "search": args.search, "evaluation": evaluation,
        "train_seconds": train_seconds, "devices": [str(d) for d in mesh.devices.flat], "config": to_dict(config),
        "versions": versions(),
    }  # fmt: skip
    if evaluation:  # the policy's own launches beside the evaluated ones, without a search of their own
        result["mode_sets"] = []
    for eval_seed in args.eval_seeds:
        with stage(f"evaluating on the unseen planes of eval_seed={eval_seed}, with their best launches"):
            unseen = unseen_fleet(dataclasses.replace(config, eval_seed=eval_seed))
            s = evaluation_set(dataclasses.replace(evaluated, eval_seed=eval_seed), states, SEARCHES[args.search],
                               args.best_launch_cache, unseen)  # fmt: skip
            result["sets"].append(s)
            if evaluation:
                mode = evaluation_set(dataclasses.replace(config, eval_seed=eval_seed), states, None, unseen=unseen)
                result["mode_sets"].append(mode)
        print_set(s, result["mode_sets"][-1] if evaluation else None)
        result["seconds"] = time.perf_counter() - started
        if args.json:  # after every set: a run cut short keeps the sets it finished
            write_json(args.json, result)
    if args.summary and args.search != "none":
        merge_summary(args.summary, args.name, summary_entry(result, args.json))
    return 0


if __name__ == "__main__":
    sys.exit(main())
