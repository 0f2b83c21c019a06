"""The ablations the paper asks for: one study at a time, each a set of variants trained over seeds.

    python experiments/ablations.py parts --json runs/ablations/parts.json         # CPU: tiny sizes, minutes
    python experiments/ablations.py history --setting onestep --json runs/ablations/history_onestep.json
    python experiments/ablations.py identity --preset fast --json runs/ablations/identity.json   # GPU
    python experiments/ablations.py --table runs/ablations/*.json                  # the markdown table
    python experiments/ablations.py --join part1.json part2.json --json learner.json  # a study run in parts

Studies (``STUDIES``; each variant changes one thing against the preset and the command line's
overrides, and ``REFERENCES`` names the variant the others are compared with):

- ``parts``: which parts of each trajectory point the VAE sees (``vae.parts``): position, velocity,
  orientation, all;
- ``history``: how many previous throws the agent sees, n = 0, 1, 2, 3, 5, 8 (``--setting`` picks
  one-step or multistep);
- ``identity``: where the agent's knowledge of the plane comes from (``identity``): the VAE's
  latents, a trivial summary of each previous throw, the true design parameters, those parameters as
  an estimator regresses them from the previous throws, nothing;
- ``kl``: the VAE's KL weight ``vae.beta`` = 0.1, 0.3, 1, 3;
- ``designs``: a store of 10, 100 or 1,000 training designs;
- ``learner``: the default learner (``ppt.config.LEARNER``, docs/method.md) with one part switched off
  at a time: the latents, the estimate, the bank's rows, relabelling, the target frame, the fit, the
  correction, the refinement, the miss critics (critics of Q, planning off), the store of 1,000.

A part that needs another goes with it: without the estimate in the state there is no plane to fit
and no bank rows (``without_plane``), and an identity study on the default does the same for the
identities that hold no estimate.

Every variant runs as ``experiments/tuning.py`` runs one (``tuning.variant_result``): its seeds train
together, and each seed's final agent is evaluated on the unseen planes of every ``--eval-seed``.
Reported per variant (``tuning.compare``): the last throw's mean miss per unseen-plane set, the mean
over the sets, a 95% t-interval over the training seeds (of each seed's mean over the sets), and the
difference to the reference with its 95% interval (seeds paired). The JSON (rewritten after every
variant, so a run cut short keeps what finished) holds that, each variant's record
(``experiments/record.py``: its config, misses, versions, device and wall times) and the command.

``--preset auto`` is ``fast`` on a GPU; on a CPU it is ``tiny`` with ``CPU_SIZES``, small enough that
a study finishes in minutes (its numbers test the program, not the ablation).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from record import last_throw, load
from tuning import compare, interval_table, variant_result

from ppt.config import PRESETS, configure, default_preset, split_overrides
from ppt.learn.config import ESTIMATED_IDENTITIES, FITTED_IDENTITIES, SETTINGS, ConfigError, TrainConfig

CPU_SIZES = ["episodes=32"]  # on top of the tiny preset: a few rounds of training per variant
# the default learner at the tiny preset's sizes, for the learner study on a CPU
TINY_LEARNER = [
    "identity=vae+estimate", "designs=3", "relabel=0.9", "action_frame=target", "critic=miss", "bank_share=0.25",
    "planner.refine_steps=2", "planner.residual_width=0.25", "planner.fit_steps=2", "planner.fit_prior=10", "estimator.designs=8", "estimator.throws=6", "estimator.histories=8", "estimator.pretrain=2",
]  # fmt: skip
REFERENCES = {
    "parts": "all", "history": "n_0", "identity": "vae", "kl": "beta_1", "designs": "store_10", "learner": "default",
}  # fmt: skip


def without_plane(config: TrainConfig, identity: str) -> list[str]:
    """``identity`` and what has to go with it where the state then holds no estimate of the plane:
    the fit (nothing to fit) and the bank's rows (their states are read by the estimator)."""
    if identity in ESTIMATED_IDENTITIES:
        return [f"identity={identity}"]
    off = ["bank_share=0"] if config.bank_share else []
    if config.planner.fit_steps and identity not in FITTED_IDENTITIES:
        off.append("planner.fit_steps=0")
    return [f"identity={identity}", *off]


def learner_variants(config: TrainConfig) -> dict[str, list[str]]:
    """The default learner and each of its parts switched off (``docs/method.md``)."""
    planning_off = ["planner.refine_steps=0", "planner.residual_width=0", "planner.fit_steps=0"]
    return {
        "default": [],
        "no_latents": ["identity=estimate"],
        "no_estimate": without_plane(config, "vae"),
        "no_bank_rows": ["bank_share=0"],
        "no_relabel": ["relabel=0"],
        "world_frame": ["action_frame=world"],
        "no_fit": ["planner.fit_steps=0"],
        "no_correction": ["planner.residual_width=0"],
        "no_refinement": planning_off,
        "critics_of_q": ["critic=reward", "bank_share=0", *planning_off],
        "store_10": ["designs=10"],
    }


def study_variants(study: str, config: TrainConfig) -> dict[str, list[str]]:
    """The variants of ``study`` as overrides of ``config`` (the preset and the command line's)."""
    if study == "parts":
        return {p: [f"vae.parts={p}"] for p in ("position", "velocity", "orientation", "all")}
    if study == "history":
        return {f"n_{n}": [f"history={n}"] for n in (0, 1, 2, 3, 5, 8)}
    if study == "identity":
        return {
            i: without_plane(config, i) for i in ("vae+estimate", "vae", "summary", "privileged", "estimate", "none")
        }
    if study == "learner":
        return learner_variants(config)
    if study == "kl":
        return {f"beta_{b:g}": [f"vae.beta={b}"] for b in (0.1, 0.3, 1.0, 3.0)}
    if study == "designs":
        return {f"store_{d}": [f"designs={d}"] for d in (10, 100, 1000)}
    raise ValueError(f"unknown study {study!r}")


STUDIES = tuple(REFERENCES)


def preset_and_sizes(preset: str, study: str | None = None) -> tuple[str, list[str]]:
    """The preset a study runs on and the overrides that come before the command line's: on a CPU
    the tiny preset, with the default learner at its sizes for the learner study."""
    if preset != "auto":
        return preset, []
    if default_preset() == "fast":
        return "fast", []
    return "tiny", CPU_SIZES + (TINY_LEARNER if study == "learner" else [])


JOINED_MUST_AGREE = ("study", "setting", "preset", "sizes", "overrides", "seeds", "eval_seeds")


def join(paths: list[Path], reference: str | None = None) -> dict:
    """One study from runs of its variants split over several calls (each file one run of this
    program): the variants together and compared with ``reference`` (default: the study's, else
    the first file's), as one run of them all would have. The runs must agree on what makes them
    comparable (``JOINED_MUST_AGREE``: the seeds above all, since the comparison pairs them), and
    each variant comes from one file only."""
    runs = [load(p) for p in paths]
    first = runs[0]
    for path, run in zip(paths[1:], runs[1:]):
        for key in JOINED_MUST_AGREE:
            if run.get(key) != first.get(key):
                raise ConfigError(f"{path} differs from {paths[0]} in {key}: {run.get(key)} against {first.get(key)}")
    variants = {}
    for path, run in zip(paths, runs):
        for name, variant in run["variants"].items():
            if name in variants:
                raise ConfigError(f"variant {name!r} is in two of the files joined (again in {path})")
            variants[name] = variant
    default = REFERENCES.get(first["study"])
    reference = reference or (default if default in variants else first["reference"])
    if reference not in variants:
        raise ConfigError(f"the reference {reference!r} is not among the joined variants ({', '.join(variants)})")
    return {
        **{k: first.get(k) for k in JOINED_MUST_AGREE}, "reference": reference, "variants": variants,
        "summary": compare(variants, reference), "seconds": sum(r["seconds"] for r in runs),
        "joined_from": [{"file": str(p), "command": r.get("command")} for p, r in zip(paths, runs)],
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("study", nargs="?", choices=STUDIES, help="which study to run")
    p.add_argument("overrides", nargs="*", help="config overrides key=value for every variant")
    p.add_argument("--setting", choices=SETTINGS, default="multistep")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto")
    p.add_argument("--variants", nargs="+", help="run only these of the study's variants")
    p.add_argument("--reference", help="the variant the others are compared with (default: the study's)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--out", type=Path, help="the sweeps' folder (default runs/ablations-<study>-<time>)")
    p.add_argument("--json", type=Path, help="write the results here (default OUT/ablations.json)")
    p.add_argument("--table", type=Path, nargs="+", help="print the table of these result files and stop")
    p.add_argument("--join", type=Path, nargs="+", help="join these runs of one study's variants into --json and stop")
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    if args.table:
        print(interval_table(args.table))
        return 0
    if args.join:
        if args.json is None:
            p.error("--join needs --json, the file the joined study goes to")
        try:
            joined = join(args.join, args.reference)
        except ConfigError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(joined, indent=2))
        print(interval_table([args.json]))
        return 0
    if args.study is None:
        p.error("name a study (or --table FILES)")
    preset, sizes = preset_and_sizes(args.preset, args.study)
    try:
        base = configure(preset, args.setting, sizes + overrides)
        variants = study_variants(args.study, base)
        chosen = args.variants or list(variants)
        unknown = [v for v in chosen if v not in variants]
        if unknown:
            raise ConfigError(f"study {args.study} has no variant {unknown[0]!r}; it has {', '.join(variants)}")
        reference = args.reference or (REFERENCES[args.study] if REFERENCES[args.study] in chosen else chosen[0])
        if reference not in chosen:
            raise ConfigError(f"the reference {reference!r} is not among the variants run ({', '.join(chosen)})")
        configs = {n: configure(preset, args.setting, sizes + overrides + variants[n]) for n in chosen}
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"ablations-{args.study}-{time.strftime('%Y%m%d-%H%M%S')}"
    path = args.json or out / "ablations.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    result = {
        "study": args.study, "setting": args.setting, "preset": preset, "sizes": sizes, "overrides": overrides,
        "reference": reference, "seeds": args.seeds, "eval_seeds": args.eval_seeds,
        "command": ["experiments/ablations.py", *(sys.argv[1:] if argv is None else argv)],
        "variants": {}, "summary": {}, "seconds": 0.0,
    }  # fmt: skip
    for name, config in configs.items():
        result["variants"][name] = variant_result(name, config, args.seeds, args.eval_seeds, out, variants[name])
        if reference in result["variants"]:
            result["summary"] = compare(result["variants"], reference)
        result["seconds"] = time.perf_counter() - started
        path.write_text(json.dumps(result, indent=2))
        print(f"{name}: unseen {[round(m, 3) for m in last_throw(result['variants'][name]['sets'])[0]]} m", flush=True)
    print(interval_table([path]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
