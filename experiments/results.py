"""The results table: several training seeds, several sets of unseen planes, beside the best launch.

    python experiments/results.py --name onestep_n5 --setting onestep --seeds 0 1 2 --eval-seeds 1 2 3 \
        history=5 [--preset P] [--search thorough] [--summary docs/results_summary.json] [--json PATH]

Trains the seeds together (``experiments/sweep.py``'s program), then evaluates every seed's final
agent on the unseen planes and targets of each ``--eval-seeds`` (as ``evaluation.seed``;
``ppt.learn.evaluation.evaluation_tasks``), and
searches the best launch for exactly those planes, launch points and targets (``ppt.oracle``), so
what the planes allow and what the agent learned are told apart. The best launch is an achievable
miss: it bounds the optimum from above (a finer search can only do better); it is not a floor for
the agent, which may beat it.

``--json`` gets the run's record (``experiments/record.py``, the shape ``tuning.py`` writes for each
variant, with the run's ``name``): per evaluation set and throw the agent's mean miss pooled over
the training seeds, each seed's, the share within 0.1 m, the best launch's mean miss and share, the
misses split by whether the best launch comes within 0.1 m; the training planes' misses; the
config, versions, device and wall times. ``--summary`` merges
``{eval_seeds, agent_mean_miss, best_launch_mean_miss}`` under ``--name`` into a summary file:
one number per evaluation set (the last throw, the one with the full history) for one-step runs,
one list per throw for multistep ones; with the seeds, search, devices, commit and the config's
main choices. ``--from-json PATH --summary FILE`` merges an earlier run's ``--json`` the same way
(one written before the record too: ``record.upgrade``); with several paths (runs of one command on
different ``--eval-seeds``, e.g. one cut short and one for the rest) it joins their sets first
(``join_results``), and ``--json`` writes the joined record.
``--best-launch-cache DIR`` lets runs that differ only in their training search each set once.
``--refine-steps``, ``--residual-width``, ``--fit-steps``, ``--fit-prior`` (``record.evaluations_of``)
evaluate the same agents' launches under those planners too (the record's ``evaluations``), and the
summary scores the most complete of them (``--from-json ... --scores policy``: the run's own planner's);
the JSON is rewritten after every set, so a run cut short keeps the sets it finished.
"""

from __future__ import annotations

import argparse
import fcntl
import functools
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from record import REACH, Scored, SetScores, device_of, evaluations_of, headline, load, planned, record
from sweep import Swept, run_sweep

from ppt import oracle
from ppt.config import PRESETS, configure, override, preset, split_overrides, to_dict, upgrade_config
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
    pairs = config.evaluation.episodes * config.episode_throws
    grid = search.grid[0] * search.grid[1] * search.grid[2]
    per_pair = search.population * search.iterations + 3 * search.gradient_steps
    return config.evaluation.designs * grid + pairs * per_pair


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
        f"then on each of {len(eval_seeds)} sets of {config.evaluation.designs} unseen planes the agents' evaluation"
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


def score(config: TrainConfig, states, fleet: Fleet) -> Scored:
    """The stacked seeds' agents on ``fleet`` under ``config``, on its ``evaluation.seed``'s episodes:
    their misses and, for a state that holds an estimate, the estimate's errors from the same flights."""
    rng = run_keys(config).evaluation
    if config.estimates:
        rewards, errors = estimates_program(config)(states, fleet, rng)
        return Scored(-np.asarray(rewards), np.asarray(errors))
    evaluate = jax.jit(jax.vmap(functools.partial(evaluation.evaluate, config=config), in_axes=(0, None, None)))
    return Scored(-np.asarray(evaluate(states, fleet, rng)))


def evaluate_set(
    config: TrainConfig,
    states,
    evaluations: dict[str, dict],
    search: oracle.SearchConfig | None = None,
    cache: Path | None = None,
) -> SetScores:
    """The unseen planes of ``config.evaluation.seed``: the agents' launches, the same agents' under each
    of ``evaluations`` (``record.evaluations_of``) and, with ``search``, the best launch on the same
    planes, launch points and targets, shared through ``cache`` with other runs on the same episodes
    (``ppt.host.best_launch_misses``)."""
    unseen = unseen_fleet(config)
    best = None if search is None else best_launch_misses(config, unseen, run_keys(config).evaluation, search, cache)
    others = {name: score(planned(config, changes), states, unseen) for name, changes in evaluations.items()}
    return SetScores(score(config, states, unseen), others, best)


def train_scores(config: TrainConfig, swept: Swept) -> Scored:
    """The training planes in the sweep's last periodic evaluation and, for a state that holds an
    estimate, the estimate's errors on them: whether the agent learned planes in general or its own."""
    miss = -np.asarray(swept.evals["train"])
    if not config.estimates:
        return Scored(miss)
    _, errors = estimates_program(config)(swept.states, swept.fleets[0], run_keys(config).evaluation)
    return Scored(miss, np.asarray(errors))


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


def checked_evaluations(args: argparse.Namespace, configs: list[TrainConfig]) -> dict[str, dict]:
    """``record.evaluations_of`` the options of ``add_evaluation_options``, each checked against
    every config now (a ConfigError), not after the training."""
    evaluations = evaluations_of(args.refine_steps, args.residual_width, args.fit_steps, args.fit_prior)
    for config in configs:
        for changes in evaluations.values():
            planned(config, changes)
    return evaluations


# What a row of the results sets by itself, not a change to the learner.
RUN_KEYS = ("history", "seed", "evaluation.seed")


def flat_keys(values: dict, prefix: str = "") -> dict:
    """The dotted keys of a nested config dict and their values."""
    out = {}
    for k, v in values.items():
        out.update(flat_keys(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def preset_overrides(config: dict) -> tuple[str, list[str]]:
    """The preset closest to a run's recorded config and the ``key=value`` changes the run made to it
    beyond ``RUN_KEYS``, read from the config itself rather than from what the run was asked: a row
    whose list is empty ran a preset's defaults. Keys that one side lacks (added or removed since) do not count;
    keys that moved into groups since count under their names now (``ppt.config.upgrade_config``)."""
    flat = flat_keys(upgrade_config(config))
    best: tuple[str, list[str]] | None = None
    for name in PRESETS:
        base = flat_keys(to_dict(preset(name, config["setting"])))
        changed = [f"{k}={flat[k]}" for k in flat if k in base and flat[k] != base[k] and k not in RUN_KEYS]
        if best is None or len(changed) < len(best[1]):
            best = (name, changed)
    return best


def summary_entry(result: dict, source: Path | None, scores: str | None = None) -> dict:
    """A results record's summary: per evaluation set, the agent's and the best launch's mean miss
    (the last throw for one-step, every throw for multistep), with what produced them. The agent's
    are those of the evaluation named ``scores``: ``policy`` (the launches of the run's own planner,
    the record's ``sets``), one of the record's ``evaluations``, or by default the most complete
    (``record.headline``)."""
    if result["search"] == "none":
        raise ValueError("it was run with --search none: no best launch to summarize")
    config, (sets, changes) = result["config"], scored(result, scores)
    pick = (lambda v: v) if config["setting"] == "multistep" else (lambda v: v[-1])  # the full history
    name, overrides = preset_overrides(config)
    return {
        "eval_seeds": [s["eval_seed"] for s in sets],
        "agent_mean_miss": [pick(s["agent_mean_miss"]) for s in sets],
        "best_launch_mean_miss": [pick(s["best_launch_mean_miss"]) for s in sets],
        "source": str(source) if source else None,
        "training_seeds": result["seeds"], "search": result["search"], "devices": result["device"]["devices"],
        "commit": result["versions"]["commit"],
        "config": {k: config.get(k) for k in ("setting", "history", "identity", "designs", "design_filter", "gradient_steps", "relabel", "critic", "action_frame", "bank_share")},
        "evaluation": changes, **({"scores": scores} if scores else {}),
        "preset": name, "overrides": overrides,
    }  # fmt: skip


def scored(result: dict, scores: str | None) -> tuple[list[dict], dict]:
    """The sets a summary scores and the planner's changes that made them (``record.evaluations_of``):
    the ``policy``'s own (the record's ``sets``, no changes), the evaluation named ``scores``, or
    by default the most complete (``record.headline``)."""
    evaluations = result["evaluations"]
    if scores is None:
        return headline(result), list(evaluations.values())[-1]["changes"] if evaluations else {}
    if scores == "policy":
        return result["sets"], {}
    if scores not in evaluations:
        raise ValueError(f"--scores {scores}: the record evaluated {['policy', *evaluations]}")
    return evaluations[scores]["sets"], evaluations[scores]["changes"]


def run_identity(result: dict) -> tuple:
    """What makes runs one command's: their seeds, search, config, device, commit, the evaluations
    they made and the training planes' scores (the same agents score the same)."""
    changes = {name: e["changes"] for name, e in result["evaluations"].items()}
    same = {k: result[k] for k in ("seeds", "search", "config", "device", "train")}
    return same, changes, result["versions"]["commit"]


def join_results(results: list[dict]) -> dict:
    """One record from runs of the same command on different ``--eval-seeds``: a run cut short
    completed by another. They must share ``run_identity``, and a set that two runs both
    evaluated must be the same to the last digit, under every evaluation (so they trained the same
    agents). The first run's record, every run's sets by evaluation seed, and each run's name, sets
    and times under ``joined_runs``."""
    first = results[0]
    sets = {None: {}, **{name: {} for name in first["evaluations"]}}  # None: the policy's launches
    for r in results:
        if run_identity(r) != run_identity(first):
            raise ValueError(
                "the runs differ in commit, config, seeds, search, evaluations, device or training planes: not one command"
            )
        for name, found in sets.items():
            for s in r["sets"] if name is None else r["evaluations"][name]["sets"]:
                seed = s["eval_seed"]
                if found.setdefault(seed, s) != s:
                    raise ValueError(f"the runs disagree on eval_seed {seed}: they did not train the same agents")
    runs = [{"name": r.get("name"), "eval_seeds": [s["eval_seed"] for s in r["sets"]],
             **{k: r.get(k) for k in ("train_seconds", "seconds")}} for r in results]  # fmt: skip
    ordered = {name: [found[k] for k in sorted(found)] for name, found in sets.items()}
    joined = {k: v for k, v in first.items() if k not in ("train_seconds", "seconds")}
    joined.update(
        sets=ordered[None],
        evaluations={name: {**e, "sets": ordered[name]} for name, e in first["evaluations"].items()},
        joined_runs=runs,
    )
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


def print_set(result: dict) -> None:
    """The last set's line: the agent's and the best launch's miss per throw (and the policy's own
    launches where another evaluation is scored)."""
    s = headline(result)[-1]
    print(
        f"eval_seed {s['eval_seed']}: agent {np.round(s['agent_mean_miss'], 3).tolist()} m, "
        f"best launch {np.round(s.get('best_launch_mean_miss', []), 3).tolist()} m (per throw)"
    )
    if result["evaluations"]:
        print(f"  the policy's mode, unrefined: {np.round(result['sets'][-1]['agent_mean_miss'], 3).tolist()} m")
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
    p.add_argument(
        "--scores",
        help="with --from-json: the evaluation the summary scores, 'policy' (the run's own planner) or one of "
        "its evaluations' names (default: the most complete)",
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
            result = join_results([load(path) for path in args.from_json])
            entry = summary_entry(result, args.json or args.from_json[0], args.scores)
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
        evaluations = checked_evaluations(args, [config])
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(plan(config, args.seeds, args.eval_seeds, args.search, jax.default_backend()), flush=True)
    out = args.out or Path("runs") / f"results-{args.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    started, ran = time.perf_counter(), versions()
    swept = run_sweep(config, args.seeds, out)
    train, sets = train_scores(config, swept), {}
    for eval_seed in args.eval_seeds:
        with stage(f"evaluating on the unseen planes of evaluation.seed={eval_seed}, with their best launches"):
            sets[eval_seed] = evaluate_set(override(config, [f"evaluation.seed={eval_seed}"]), swept.states,
                                           evaluations, SEARCHES[args.search], args.best_launch_cache)  # fmt: skip
        result = {"name": args.name, **record(
            args.seeds, sets, train, changes=evaluations, search=args.search, config=to_dict(config), versions=ran,
            device=device_of(swept.mesh.devices.flat), train_seconds=swept.seconds,
            seconds=time.perf_counter() - started,
        )}  # fmt: skip
        print_set(result)
        if args.json:  # after every set: a run cut short keeps the sets it finished
            write_json(args.json, result)
    if args.summary and args.search != "none":
        merge_summary(args.summary, args.name, summary_entry(result, args.json))
    return 0


if __name__ == "__main__":
    sys.exit(main())
