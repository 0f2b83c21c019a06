"""Identify, then plan: the plane fitted to its previous throws, the best launch searched on the fit.

    python experiments/identify_then_plan.py --size cpu --eval-seeds 1 2 3 --json runs/identify_then_plan.json
    python experiments/identify_then_plan.py --size gpu --eval-seeds 1 2 3 --bench-planes 1024 --json ...

Every accuracy figure in ppt is read against the best launch, which knows the plane exactly; an
agent knows it only from its previous throws. This program plays the controls engineer: on the
unseen planes and episodes of each ``--eval-seeds`` (as ``evaluation.seed``; ``ppt.learn.evaluation.evaluation_tasks``, the
episodes ``experiments/results.py`` scores, their first ``--episodes``), throw k of an episode
(k = 0..history) fits the plane's design to the episode's k previous throws (``ppt.identify``,
through the simulator), searches the best launch on the fitted plane (``ppt.oracle.best_launch``)
and flies that launch on the true plane; the throw joins the history. Conditions: the recorded
paths as flown (``noiseless``), with Gaussian noise of 1 cm and 5 cm on every recorded coordinate
(``noise_1cm``, ``noise_5cm``), and the landing point alone (``landing``).

Per set, condition and throw k (= n previous throws) the JSON holds: the mean miss, beside the
true plane's best launch for the same launch point and target (same search), the identification's
parameter error (RMS over the free coordinates, half-widths; the prior's mean at n = 0), the
predicted-landing error of ``--fresh`` random launches (the fitted plane's landing against the
true plane's, metres), the fit's residual and the wall time of the decision (identify + plan; the
first throw's includes compiling). ``--agent-json`` (a results.py ``--json``) adds the agent's
mean miss per throw of the same sets. ``--bench-planes N`` times one decision for N fresh planes
(drawn and built on the device, ``ppt.sim.design_model``) with 5 previous throws each.
Versions, devices and the commit are recorded as results.py records them.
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
import numpy as np

from ppt import identify as idf
from ppt import oracle
from ppt.config import PRESETS, configure, split_overrides, to_dict
from ppt.host import run_keys, unseen_fleet
from ppt.learn import evaluation, task
from ppt.report import write_json
from ppt.sim.design_model import design_fleet, template_fleet
from ppt.sim.plane import sample_designs
from ppt.sim.throw import launch_from_action, throw
from ppt.versions import versions

# --size: how many episodes, how hard the fit and the search work.
SIZES = {
    "tiny": {"episodes": 2, "identify": idf.IdentifyConfig(starts=1, steps=3, prior_samples=1024),
             "search": oracle.SearchConfig(grid=(3, 5, 3), population=4, elites=1, iterations=1)},
    "cpu": {"episodes": 4, "identify": idf.IdentifyConfig(starts=1, steps=4), "search": oracle.CHEAP},
    "gpu": {"episodes": 300, "identify": idf.IdentifyConfig(starts=2, steps=4), "search": oracle.MEDIUM},
}  # fmt: skip
CONDITIONS = {  # name: (noise per recorded coordinate, metres; what the fit observes)
    "noiseless": (0.0, "path"),
    "noise_1cm": (0.01, "path"),
    "noise_5cm": (0.05, "path"),
    "landing": (0.0, "landing"),
}
FIT_NOISE_FLOOR = 0.01  # the fit's assumed noise where the paths have none: the prior's scale beside them


def _take_throw(x, k):
    return jax.tree.map(lambda a: a[k], x)


_PROGRAMS: dict = {}


def _program(kind: str, config, *parts, make):
    """One jitted program per kind and setting, shared by every set and condition: sets differ in
    ``evaluation.seed`` alone, which no program reads (the key holds what they do read)."""
    key = (kind, repr((config.flight, config.task.bounds, config.ranges)), *map(repr, parts))
    if key not in _PROGRAMS:
        _PROGRAMS[key] = make()
    return _PROGRAMS[key]


def decision_program(config, fit: idf.IdentifyConfig, search: oracle.SearchConfig):
    """The jitted decision of E episodes' throw k: fit the planes to their previous throws, search the
    best launch on the fits; (template, throws, prior, launch, target, rng) -> (Identified, actions (E, 3))."""
    flight, bounds = config.flight, config.task.bounds

    def decide(template, throws, prior, launch, target, rng):
        fit_rng, plan_rng = jax.random.split(rng)
        fitted = idf.identify(template, throws, config.ranges, prior, flight, fit, fit_rng)
        fleet = design_fleet(fitted.vertices, template)
        found = oracle.best_launch(fleet, jnp.arange(launch.shape[0]), launch, target, bounds, flight, search, plan_rng)
        return fitted, found.action

    return _program("decide", config, fit, search, make=lambda: jax.jit(decide))


def fly_program(config):
    """Throws of actions (E, 3) from launch points at targets (E, 3) on the true planes: the flights."""

    def fly(fleet, design, action, launch, target):
        return throw(fleet.take(design), launch_from_action(action, launch, config.task.bounds), target, config.flight)

    return _program("fly", config, make=lambda: jax.jit(fly))


def landing_program(config):
    """Where planes (N, 10, 3) land from launches (N, m, ...): (template, vertices, launch) -> (N, m, 3)."""

    def land(template, vertices, launch):
        return idf.predicted_landings(template, vertices, launch, config.flight)

    return _program("land", config, make=lambda: jax.jit(land))


def run_condition(name, config, unseen, template, prior, tasks, fit, search, fresh: int, rng) -> dict:
    """One condition on one set: per throw k, the misses, errors and times (lists over k)."""
    noise, observe = CONDITIONS[name]
    fit = dataclasses.replace(fit, observe=observe, noise=max(noise, FIT_NOISE_FLOOR))
    decide = decision_program(config, fit, search)
    fly = fly_program(config)
    land = functools.partial(landing_program(config), template)
    E, T = tasks.design.shape[0], tasks.launch.shape[0]
    n = T - 1
    truth = task.design_parameters(unseen.vertices[tasks.design], config.ranges)
    bounds = config.task.bounds
    fresh_actions = jnp.asarray(bounds.low) + jax.random.uniform(jax.random.fold_in(rng, 7), (E, fresh, 3)) * (
        jnp.asarray(bounds.high - bounds.low)
    )
    points = int(config.flight.record_points)
    zeros = jnp.zeros((E, n, points, 3))
    launch0 = launch_from_action(jnp.zeros((E * n, 3)), jnp.zeros(3), bounds)
    history = idf.Throws(
        launch=jax.tree.map(lambda x: x.reshape(E, n, *x.shape[1:]), launch0),
        points=zeros, mask=jnp.zeros((E, n, points), bool), landing=jnp.zeros((E, n, 3)),
        available=jnp.zeros((E, n), bool),
    )  # fmt: skip
    # committed to the device, as the history after a throw is: an uncommitted first history made
    # the decision compile twice (the jit's key holds whether its arguments are committed)
    history = jax.device_put(history, jax.devices()[0])
    out = {k: [] for k in ("miss", "parameter_error", "landing_error", "residual", "decision_seconds")}
    for k in range(T):
        launch, target = tasks.launch[k], tasks.target[k]
        key = jax.random.fold_in(rng, k)
        started = time.perf_counter()
        fitted, action = decide(template, history, prior, launch, target, key)
        action = jax.block_until_ready(action)
        out["decision_seconds"].append(time.perf_counter() - started)
        flight = fly(unseen, tasks.design, action, launch, target)
        miss = np.asarray(-task.reward(flight, task.task_features(launch, target)))
        out["miss"].append(float(miss.mean()))
        out["residual"].append(float(np.asarray(fitted.residual).mean()))
        err = np.asarray(fitted.parameters - truth)
        out["parameter_error"].append(float(np.sqrt(np.mean(err**2))))
        fresh_launch = launch_from_action(fresh_actions.reshape(-1, 3), jnp.repeat(launch, fresh, axis=0), bounds)
        fresh_launch = jax.tree.map(lambda x: x.reshape(E, fresh, *x.shape[1:]), fresh_launch)
        true_land = land(unseen.vertices[tasks.design], fresh_launch)
        fit_land = land(fitted.vertices, fresh_launch)
        out["landing_error"].append(float(np.nanmean(np.linalg.norm(np.asarray(fit_land - true_land), axis=-1))))
        if k < n:  # the throw joins the history, as recorded (with the condition's noise)
            noise_key = jax.random.fold_in(key, 1)
            pts = flight.trajectory[..., :3] + noise * jax.random.normal(noise_key, flight.trajectory[..., :3].shape)
            landing = flight.landing_position + noise * jax.random.normal(jax.random.fold_in(noise_key, 1), (E, 3))
            launch_state = launch_from_action(action, launch, bounds)
            history = history.replace(
                launch=jax.tree.map(lambda h, x, k=k: h.at[:, k].set(x), history.launch, launch_state),
                points=history.points.at[:, k].set(pts), mask=history.mask.at[:, k].set(flight.mask),
                landing=history.landing.at[:, k].set(jnp.nan_to_num(landing)),
                available=history.available.at[:, k].set(True),
            )  # fmt: skip
        print(f"  {name} throw {k}: miss {out['miss'][-1]:.3f} m, parameter error {out['parameter_error'][-1]:.3f}, "
              f"landing error {out['landing_error'][-1]:.3f} m, {out['decision_seconds'][-1]:.1f} s",
              file=sys.stderr, flush=True)  # fmt: skip
    return out


def bench(planes: int, config, template, prior, fit, search, repeats: int = 3) -> dict:
    """Wall time of one decision (identify from 5 throws + plan) for ``planes`` fresh planes,
    drawn and built on the device: compile, then the median of ``repeats`` runs; the fit alone
    likewise, so the plan's share is the difference."""
    rng = jax.random.key(0)
    n = 5
    vertices = sample_designs(rng, planes, config.ranges).vertices
    fleet = jax.jit(design_fleet)(vertices, template)
    bounds = config.task.bounds
    key_l, key_t, key_a = jax.random.split(rng, 3)
    launch_points = task.sample_launches(key_l, planes, config.task)
    target = task.sample_targets(key_t, planes, config.task)
    action = jnp.asarray(bounds.low) + jax.random.uniform(key_a, (planes * n, 3)) * jnp.asarray(
        bounds.high - bounds.low
    )
    states = launch_from_action(action, jnp.repeat(launch_points, n, axis=0), bounds)
    flights = throw(fleet.take(jnp.repeat(jnp.arange(planes), n)), states, jnp.zeros(3), config.flight)
    reshape = lambda x: x.reshape(planes, n, *x.shape[1:])  # noqa: E731
    throws = idf.throws_from_flights(
        jax.tree.map(reshape, states), jax.tree.map(reshape, flights), jnp.ones((planes, n), bool)
    )
    decide = functools.partial(decision_program(config, fit, search), template)
    started = time.perf_counter()
    jax.block_until_ready(decide(throws, prior, launch_points, target, rng))
    first = time.perf_counter() - started
    times = []
    for i in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(decide(throws, prior, launch_points, target, jax.random.fold_in(rng, i)))
        times.append(time.perf_counter() - started)
    fit_alone = jax.jit(lambda throws, prior, rng: idf.identify(template, throws, config.ranges, prior,
                                                                config.flight, fit, rng))  # fmt: skip
    jax.block_until_ready(fit_alone(throws, prior, rng))
    fit_times = []
    for i in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(fit_alone(throws, prior, jax.random.fold_in(rng, i)))
        fit_times.append(time.perf_counter() - started)
    build = jax.jit(design_fleet)
    jax.block_until_ready(build(vertices, template))
    started = time.perf_counter()
    jax.block_until_ready(build(vertices, template))
    return {"planes": planes, "previous_throws": n, "first_call_seconds": first, "decision_seconds": times,
            "median_decision_seconds": float(np.median(times)), "fit_seconds": fit_times,
            "median_fit_seconds": float(np.median(fit_times)), "build_fleet_seconds": time.perf_counter() - started}  # fmt: skip


def figures(results: list[dict], folder: Path) -> list[Path]:
    """Miss against n (beside the true plane's best launch) and parameter error against n, every
    set and condition of ``results`` (this program's JSONs): two PNGs in ``folder``."""
    import matplotlib.pyplot as plt

    from ppt.report import finish_figure

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for metric, label, name in (
        ("miss", "mean miss (m)", "miss_against_n.png"),
        ("parameter_error", "parameter error (RMS, half-widths)", "parameter_error_against_n.png"),
    ):
        fig, ax = plt.subplots(figsize=(6, 4))
        for result in results:
            for s in result["sets"]:
                for cond in CONDITIONS:
                    if cond in s:
                        values = s[cond][metric]
                        ax.plot(range(len(values)), values, marker="o", label=f"set {s['eval_seed']} {cond}")
                if metric == "miss":
                    best = s["best_launch_mean_miss"]
                    ax.plot(range(len(best)), best, "k--", alpha=0.5, label=f"set {s['eval_seed']} best launch")
                    if "agent_mean_miss" in s:  # the agent's own episodes of the set (--agent-json)
                        agent = s["agent_mean_miss"]
                        ax.plot(range(len(agent)), agent, "s:", label=f"set {s['eval_seed']} agent")
        if metric == "miss":  # n = 0 misses by a metre, the rest by centimetres
            ax.set_yscale("log")
        paths.append(finish_figure(fig, ax, folder / name, "n previous throws", label))
    return paths


def table(results: list[dict]) -> str:
    """A markdown table per set and condition: per n, the miss, the best launch's, their ratio, the
    parameter and predicted-landing errors and the decision's seconds."""
    lines = ["| set | condition | n | miss (m) | best launch (m) | ratio | parameter error | landing error (m) | decision (s) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for result in results:
        for s in result["sets"]:
            for cond in CONDITIONS:
                if cond not in s:
                    continue
                c = s[cond]
                for n, miss in enumerate(c["miss"]):
                    lines.append(
                        f"| {s['eval_seed']} | {cond} | {n} | {miss:.3f} | {s['best_launch_mean_miss'][n]:.3f} | "
                        f"{c['ratio_to_best_launch'][n]:.2f} | {c['parameter_error'][n]:.3f} | "
                        f"{c['landing_error'][n]:.3f} | {c['decision_seconds'][n]:.1f} |"
                    )
    return "\n".join(lines)


def agent_misses(path: Path | None) -> dict:
    """eval_seed -> the agent's mean miss per throw, from a results.py ``--json``."""
    if path is None:
        return {}
    result = json.loads(path.read_text())
    return {s["eval_seed"]: s["agent_mean_miss"] for s in result["sets"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value, anywhere on the line")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="cpu", help="the TrainConfig preset")
    p.add_argument("--size", choices=list(SIZES), default="cpu", help="episodes, fit and search (tiny, cpu, gpu)")
    p.add_argument("--episodes", type=int, help="episodes per set (default: the size's)")
    p.add_argument("--eval-seeds", type=int, nargs="*", default=[1, 2, 3], help="none: --bench-planes alone")
    p.add_argument("--conditions", nargs="+", choices=list(CONDITIONS), default=list(CONDITIONS))
    p.add_argument("--fresh", type=int, default=8, help="fresh launches per episode for the predicted-landing error")
    p.add_argument("--agent-json", type=Path, help="a results.py --json: the agent's misses beside")
    p.add_argument("--bench-planes", type=int, default=0, help="also time one decision for this many fresh planes")
    p.add_argument("--bench-repeats", type=int, default=3, help="timed decisions (and fits) after the first")
    p.add_argument("--json", type=Path, help="write everything here")
    p.add_argument("--from-json", type=Path, nargs="+", help="run nothing: draw --figures from these JSONs")
    p.add_argument("--figures", type=Path, help="a folder for the figures (miss and parameter error against n)")
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    if args.from_json:
        if not args.figures:
            p.error("--from-json needs --figures")
        results = [json.loads(path.read_text()) for path in args.from_json]
        for path in figures(results, args.figures):
            print(path)
        print(table(results))
        return 0
    size = SIZES[args.size]
    fit, search = size["identify"], size["search"]
    episodes = args.episodes or size["episodes"]
    agents = agent_misses(args.agent_json)
    result = {
        "command": " ".join(["python", "experiments/identify_then_plan.py", *(sys.argv[1:] if argv is None else argv)]),
        "size": args.size, "episodes": episodes, "identify": dataclasses.asdict(fit),
        "search": dataclasses.asdict(search), "fit_noise_floor": FIT_NOISE_FLOOR,
        "devices": [str(d) for d in jax.devices()], "platform": jax.default_backend(),
        "versions": versions(), "sets": [],
    }  # fmt: skip
    started = time.perf_counter()
    for seed in args.eval_seeds:
        config = configure(args.preset, "multistep", [*overrides, f"evaluation.seed={seed}"])
        result["config"] = to_dict(config)
        unseen = unseen_fleet(config)
        template = template_fleet()
        prior = idf.design_prior(config.ranges, fit.prior_samples)
        rng = run_keys(config).evaluation
        tasks = evaluation.evaluation_tasks(config, unseen.num_designs, rng)
        count = min(episodes, tasks.design.shape[0])
        tasks = tasks.replace(
            design=tasks.design[:count], launch=tasks.launch[:, :count], target=tasks.target[:, :count]
        )
        best = jax.jit(oracle.best_launch_episodes, static_argnums=(4, 5, 6))(
            unseen, tasks.design, tasks.launch, tasks.target, config.task.bounds, config.flight, search,
            jax.random.key(0),
        )  # fmt: skip
        entry = {
            "eval_seed": seed,
            "episodes": count,
            "best_launch_mean_miss": np.asarray(best.miss).mean(axis=1).tolist(),
        }
        if seed in agents:
            entry["agent_mean_miss"] = agents[seed]
        print(
            f"eval_seed {seed}: best launch {np.round(entry['best_launch_mean_miss'], 3).tolist()} m", file=sys.stderr
        )
        result["sets"].append(entry)
        for name in args.conditions:
            entry[name] = run_condition(name, config, unseen, template, prior, tasks, fit, search, args.fresh, rng)
            entry[name]["ratio_to_best_launch"] = (
                np.asarray(entry[name]["miss"]) / np.asarray(entry["best_launch_mean_miss"])
            ).tolist()
            if args.json:  # after every condition: a run cut short keeps what it measured
                write_json(args.json, result)
    if args.bench_planes:
        config = configure(args.preset, "multistep", overrides)
        template = template_fleet()
        prior = idf.design_prior(config.ranges, fit.prior_samples)
        result["bench"] = bench(args.bench_planes, config, template, prior, fit, search, args.bench_repeats)
        print(f"one decision for {args.bench_planes} planes: {result['bench']['median_decision_seconds']:.2f} s, "
              f"the fit alone {result['bench']['median_fit_seconds']:.2f} s", file=sys.stderr)  # fmt: skip
    result["wall_seconds"] = time.perf_counter() - started
    if args.json:
        write_json(args.json, result)
    if args.figures and result["sets"]:
        figures([result], args.figures)
    for s in result["sets"]:
        for name in args.conditions:
            ratio = s[name]["ratio_to_best_launch"]
            print(f"eval_seed {s['eval_seed']} {name}: miss {np.round(s[name]['miss'], 3).tolist()} "
                  f"ratio {np.round(ratio, 2).tolist()}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
