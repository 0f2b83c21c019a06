"""Two runs' training seeds paired: each seed's final miss on the unseen planes (the last throw of
an episode), the per-seed difference and its 95% t-interval.

A run is one of:
- a sweep's folder (``experiments/sweep.py``, ``experiments/results.py --out``): one ``seed_<k>``
  folder per training seed, its miss the last periodic evaluation in ``eval.csv`` (the unseen
  planes of the config's ``evaluation.seed``);
- a ``results.py --json`` file: each seed's miss averaged over the file's evaluation sets (those of
  its most complete evaluation, as its summary);
- ``FILE.json#VARIANT`` of a ``tuning.py`` or ``ablations.py`` JSON: likewise, for that variant;
  ``FILE.json#VARIANT/refined`` for the same agents' refined launches (``tuning.py --refine-steps``),
  ``FILE.json#VARIANT/refined_residual`` for those corrected by previous throws (``--residual-width``),
  ``FILE.json#VARIANT/fitted`` for those of states whose plane was fitted to those throws (``--fit-steps``).
Several runs of disjoint seeds join with ``+`` (``a.json#v+b.json#v``). Seeds are paired by
number, so both sides must hold the same seeds, and JSON runs the same evaluation sets.

    python experiments/notebook/paired.py docs/results/gpu_h200/sweeps/onestep_n5 docs/results/gpu_h200/sweeps/onestep_n0 \
        --json docs/results/gpu_h200/paired_n5_n0.json
    python experiments/notebook/paired.py "docs/tuning/a.json#designs_1000" docs/results/cpu_onestep/onestep_n5.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/, whose scripts this one imports
from record import headline, load, seed_means  # noqa: E402
from tuning import t_interval  # noqa: E402

from ppt.report import write_json  # noqa: E402

UNSEEN = 1  # eval.csv's split column: 0 the training planes, 1 the unseen planes


def final_unseen_miss(run: Path) -> float:
    """The mean miss (m) of the last evaluation's last throw on the unseen planes of one run."""
    rows = np.genfromtxt(run / "eval.csv", delimiter=",", names=True)
    rows = rows[rows["split"] == UNSEEN]
    if rows.size == 0:
        raise ValueError(f"{run / 'eval.csv'} has no evaluation on the unseen planes")
    rows = rows[rows["step"] == rows["step"].max()]
    return float(-rows["mean"][rows["throw_number"] == rows["throw_number"].max()][0])


def sweep_misses(sweep: Path) -> dict[int, float]:
    runs = sorted(p for p in sweep.glob("seed_*") if (p / "eval.csv").is_file())
    if not runs:
        raise ValueError(f"{sweep} holds no seed_*/eval.csv")
    return {int(p.name.split("_")[1]): final_unseen_miss(p) for p in runs}


def json_misses(path: Path, variant: str | None) -> tuple[dict[int, float], list[int]]:
    """Each seed's last-throw miss averaged over the evaluation sets of a results JSON (the launches
    its summary scores, ``record.headline``), or of ``variant`` in a tuning or ablations JSON; and
    those sets' ``eval_seed``s. Either shape, the record or the one before it (``record.load``)."""
    data = load(path)
    if variant is None:
        if "variants" in data:
            raise ValueError(f"{path} is no results.py JSON: name a variant as {path}#VARIANT")
        sets = headline(data)
    else:
        variant, _, evaluation = variant.partition("/")
        if variant not in data.get("variants", {}):
            raise ValueError(f"{path} has no variant {variant!r}; it has {', '.join(data.get('variants', {}))}")
        run = data["variants"][variant]
        if evaluation and evaluation not in run["evaluations"]:
            raise ValueError(
                f"{path}#{variant} has no {evaluation!r} evaluation (tuning.py --refine-steps writes 'refined', "
                "with --residual-width 'refined_residual', with --fit-steps 'fitted')"
            )
        sets = run["evaluations"][evaluation]["sets"] if evaluation else run["sets"]
    return dict(zip(data["seeds"], seed_means(sets).tolist())), [s["eval_seed"] for s in sets]


def seed_misses(source: str | Path) -> tuple[dict[int, float], list[int] | None]:
    """Per training seed the final unseen miss of ``source`` (see the module's docstring) and the
    evaluation sets it averages (None for a sweep's folder)."""
    misses, sets = {}, set()
    for part in str(source).split("+"):
        path, _, variant = part.partition("#")
        found, eval_seeds = (
            (sweep_misses(Path(path)), None) if Path(path).is_dir() else json_misses(Path(path), variant or None)
        )
        if set(found) & set(misses):
            raise ValueError(f"{part} repeats seeds {sorted(set(found) & set(misses))} of the runs joined before it")
        misses.update(found)
        sets.add(None if eval_seeds is None else tuple(eval_seeds))
    if len(sets) > 1:
        raise ValueError(f"the runs joined in {source} were evaluated on different sets: {sorted(map(str, sets))}")
    only = sets.pop()
    return misses, None if only is None else list(only)


def paired(a: str | Path, b: str | Path) -> dict:
    """Per seed the misses of runs ``a`` and ``b``, and ``a - b`` with its mean's 95% t-interval."""
    (ma, sets_a), (mb, sets_b) = seed_misses(a), seed_misses(b)
    if set(ma) != set(mb):
        raise ValueError(f"the runs trained different seeds: {sorted(ma)} against {sorted(mb)}")
    if sets_a != sets_b:
        raise ValueError(f"the runs were evaluated on different sets: {sets_a} against {sets_b}")
    seeds = sorted(ma)
    diff = np.array([ma[s] - mb[s] for s in seeds])
    mean, low, high = t_interval(diff)
    reference = float(np.mean([mb[s] for s in seeds]))
    return {
        "a": str(a), "b": str(b), "seeds": [f"seed_{s}" for s in seeds], "eval_seeds": sets_a,
        "a_miss": [ma[s] for s in seeds], "b_miss": [mb[s] for s in seeds],
        "difference": diff.tolist(), "difference_mean": mean, "difference_95": [low, high],
        "relative_change": mean / reference,
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", help="a sweep folder, a results JSON or TUNING.json#VARIANT; several joined with +")
    p.add_argument("b", help="the run it is compared with, same seeds")
    p.add_argument("--json", type=Path, help="write the result here")
    args = p.parse_args(argv)
    try:
        result = paired(args.a, args.b)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyError as err:
        print(f"error: {args.a} or {args.b} is no results, tuning or ablations JSON: it lacks {err}", file=sys.stderr)
        return 2
    low, high = result["difference_95"]
    print(
        f"{args.a} - {args.b}, seeds paired ({len(result['seeds'])}): {result['difference_mean']:+.3f} m "
        f"(95% interval {low:+.3f} to {high:+.3f}; {100 * result['relative_change']:+.0f}%)"
    )
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
