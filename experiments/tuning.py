"""Which training settings matter: variants of one config, each trained over seeds, on several unseen-plane sets.

    python experiments/tuning.py --setting onestep --preset fast --variants base designs_100 \
        --seeds 0 1 --eval-seeds 1 2 3 --json runs/tuning.json [key=value ...]
    python experiments/tuning.py ... critic=miss action_frame=target --refine-steps 10 --residual-width 0.2 \
        --fit-steps 3 --fit-prior 1
    python experiments/tuning.py --table runs/tuning-*.json      # the markdown table of results so far

Each variant is the preset plus the command line's overrides plus the variant's own (``VARIANTS``);
its seeds train together (``experiments/sweep.py``'s program) and every seed's final agent is
evaluated on the unseen planes of each ``--eval-seeds`` (as ``evaluation.seed``; ``experiments/results.py``'s evaluation)
and on its own training planes, so a variant that memorizes its planes is told apart from one
that learns planes in general. Each variant's entry in the JSON is its record
(``experiments/record.py``: the shape ``results.py`` writes for a run) with its own overrides; the
JSON is rewritten after every variant, so a run cut short keeps what finished. For the best launch
on the same planes and targets, run ``results.py``. ``--table`` reads JSONs of either shape
(``record.load``), the ones under ``docs/tuning/`` written before the record among them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from record import device_of, last_throw, load, record, seed_means
from results import add_evaluation_options, checked_evaluations, evaluate_set, train_scores
from scipy import stats
from sweep import run_sweep

from ppt.config import PRESETS, configure, override, split_overrides, to_dict
from ppt.learn.config import SETTINGS, ConfigError
from ppt.report import write_json
from ppt.versions import versions

# Each variant changes one thing against ``base`` (the preset as it is), so its row reads as the
# effect of that one thing; the last rows combine what helped.
VARIANTS: dict[str, list[str]] = {
    "base": [],
    "designs_100": ["designs=100"],
    "designs_1000": ["designs=1000"],
    "gradient_steps_x4": ["gradient_steps=512"],  # x4 the fast preset's
    "gradient_steps_64": ["gradient_steps=64"],  # x4 the cpu preset's: one gradient step per throw
    "learning_rate_3e-4": ["sac.learning_rate=3e-4"],
    "episodes_x2": ["episodes=61440"],
    "history_0": ["history=0"],
    "designs_100_history_0": ["designs=100", "history=0"],
    "designs_100_gradient_steps_x4": ["designs=100", "gradient_steps=512"],
    "designs_1000_episodes_x2": ["designs=1000", "episodes=61440"],
    "identity_summary": ["identity=summary"],  # each previous throw's launch and touchdown, not its latent
    "identity_privileged": ["identity=privileged"],  # the plane's true parameters, not its history
    "identity_estimate": ["identity=estimate"],  # those parameters as regressed from the history
    # hindsight: part of every SAC batch aimed at new targets, rewards from the stored trajectories
    "designs_1000_relabel_0.5": ["designs=1000", "relabel=0.5"],
    "designs_1000_relabel_0.9": ["designs=1000", "relabel=0.9"],
    "designs_1000_gradient_steps_64": ["designs=1000", "gradient_steps=64"],  # x4 the cpu preset's
    "designs_1000_gradient_steps_64_relabel_0.9": ["designs=1000", "gradient_steps=64", "relabel=0.9"],
    "designs_1000_gradient_steps_256_relabel_0.9": ["designs=1000", "gradient_steps=256", "relabel=0.9"],
    # what else might limit an agent that reads its history: the networks' width, the latent's size
    "hidden_512x2": ["sac.hidden=[512,512]"],
    "hidden_256x3": ["sac.hidden=[256,256,256]"],  # a third layer: a more precise regression of the miss
    "vae_latent_16": ["vae.latent=16"],
    # the yaw counted from the target's bearing: one map from distance to launch for every bearing
    "target_frame": ["action_frame=target"],
    "target_frame_privileged": ["action_frame=target", "identity=privileged"],
    # the critics regress the miss vector, smooth where the miss's cone has its kink
    "miss_critic_frame": ["critic=miss", "action_frame=target"],
    "miss_critic_frame_privileged": ["critic=miss", "action_frame=target", "identity=privileged"],
}


def variant_result(
    name: str,
    config,
    seeds: list[int],
    eval_seeds: list[int],
    out: Path,
    overrides: list[str] | None = None,
    evaluations: dict[str, dict] | None = None,
) -> dict:
    """Train ``config``'s seeds and evaluate them on the unseen planes of every ``eval_seeds`` and on
    their training planes: the record of ``experiments/record.py``, with the variant's own
    ``overrides`` (default ``VARIANTS[name]``). ``evaluations`` (``record.evaluations_of``): the same
    agents again under each, its sets under its name."""
    started, ran = time.perf_counter(), versions()
    swept = run_sweep(config, seeds, out / name)
    changes = evaluations or {}
    sets = {e: evaluate_set(override(config, [f"evaluation.seed={e}"]), swept.states, changes) for e in eval_seeds}
    return {
        "overrides": VARIANTS[name] if overrides is None else overrides,
        **record(
            seeds, sets, train_scores(config, swept), changes=changes, search="none", config=to_dict(config),
            versions=ran, device=device_of(swept.mesh.devices.flat), train_seconds=swept.seconds,
            seconds=time.perf_counter() - started,
        ),
    }  # fmt: skip


def t_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): Student's t interval of the mean of ``values`` (NaN bounds for fewer than 2)."""
    values = np.asarray(values, dtype=float)
    mean = float(values.mean())
    if len(values) < 2:
        return mean, float("nan"), float("nan")
    half = float(stats.t.ppf(0.5 + level / 2, len(values) - 1) * values.std(ddof=1) / np.sqrt(len(values)))
    return mean, mean - half, mean + half


def compare(variants: dict[str, dict], reference: str) -> dict[str, dict]:
    """Per variant: its unseen miss per set and over the sets, the 95% interval over training seeds
    (of the seeds' means over the sets), and its difference to ``reference`` (the seeds paired:
    every variant trains the same seeds), with that difference's 95% interval (NaN while the
    reference has not run)."""
    base = seed_means(variants[reference]["sets"]) if reference in variants else None
    out = {}
    for name, v in variants.items():
        per_set, own = last_throw(v["sets"])[0], seed_means(v["sets"])
        mean, low, high = t_interval(own)
        paired = base is not None and len(own) == len(base)
        diff, d_low, d_high = t_interval(own - base) if paired else (float("nan"),) * 3
        out[name] = {
            "unseen_mean_miss": per_set.tolist(), "mean_over_sets": float(per_set.mean()),
            "seed_means": own.tolist(), "interval_95": [low, high],
            "difference_to_reference": diff, "difference_interval_95": [d_low, d_high],
        }  # fmt: skip
    return out


def interval_table(paths: list[Path]) -> str:
    """A markdown table of the studies in the given JSONs (``experiments/ablations.py``'s): per
    variant the unseen miss per set, their mean, its 95% interval over seeds, and the difference to
    the study's reference with its 95% interval."""
    rows = ["| study | setting | variant | unseen, per set (m) | mean (95% CI) | vs reference (95% CI) | train s |",
            "| --- | --- | --- | --- | --- | --- | ---: |"]  # fmt: skip
    for path in paths:
        result = load(path)
        for name, c in compare(result["variants"], result["reference"]).items():
            low, high = c["interval_95"]
            d_low, d_high = c["difference_interval_95"]
            versus = (
                "reference"
                if name == result["reference"]
                else f"{c['difference_to_reference']:+.3f} ({d_low:+.3f}, {d_high:+.3f})"
            )
            rows.append(
                f"| {result['study']} | {result['setting']} | {name} "
                f"| {' / '.join(f'{m:.3f}' for m in c['unseen_mean_miss'])} "
                f"| {c['mean_over_sets']:.3f} ({low:.3f}, {high:.3f}) | {versus} "
                f"| {result['variants'][name]['train_seconds']:.0f} |"
            )
    return "\n".join(rows)


def table(paths: list[Path]) -> str:
    """A markdown table of every variant in the given JSONs: unseen miss per set, their mean, the
    spread of the seeds' means, and the training planes' miss."""
    rows = ["| setting | variant | unseen, per set (m) | mean | seed spread | training planes | train s |",
            "| --- | --- | --- | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for path in paths:
        result = load(path)
        for name, v in result["variants"].items():
            per_set, seeds = last_throw(v["sets"])[0], seed_means(v["sets"])
            rows.append(
                f"| {result['setting']} | {name} | {' / '.join(f'{m:.3f}' for m in per_set)} "
                f"| {per_set.mean():.3f} | {seeds.min():.3f} to {seeds.max():.3f} "
                f"| {v['train']['agent_mean_miss'][-1]:.3f} | {v['train_seconds']:.0f} |"
            )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value for every variant")
    p.add_argument("--setting", choices=SETTINGS, default="onestep")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=["base"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--out", type=Path, help="the sweeps' folder (default runs/tuning-<time>)")
    p.add_argument("--json", type=Path, help="write the results here (rewritten after every variant)")
    p.add_argument("--table", type=Path, nargs="+", help="print the table of these result files and stop")
    add_evaluation_options(p)
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    if args.table:
        print(table(args.table))
        return 0
    try:
        configs = {n: configure(args.preset, args.setting, overrides + VARIANTS[n]) for n in args.variants}
        evaluations = checked_evaluations(args, list(configs.values()))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"tuning-{time.strftime('%Y%m%d-%H%M%S')}"
    result = {"setting": args.setting, "preset": args.preset, "overrides": overrides, "seeds": args.seeds,
              "eval_seeds": args.eval_seeds, "variants": {}}  # fmt: skip
    for name, config in configs.items():
        v = result["variants"][name] = variant_result(
            name, config, args.seeds, args.eval_seeds, out, evaluations=evaluations
        )
        refined = "".join(
            f", {key.replace('_', ' ')} {np.round(last_throw(e['sets'])[0], 3).tolist()} m"
            for key, e in v["evaluations"].items()
        )
        print(f"{name}: unseen {np.round(last_throw(v['sets'])[0], 3).tolist()} m{refined}, "
              f"training planes {v['train']['agent_mean_miss'][-1]:.3f} m", flush=True)  # fmt: skip
        if args.json:
            write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
