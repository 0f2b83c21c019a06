"""The main job end to end: ``python -m ppt.train`` from an empty compilation cache, then again warm.

    python experiments/bench_main.py --json docs/bench_main_gpu.json -- --setting multistep --no-clip
    python experiments/bench_main.py --code /path/to/other/checkout --json before.json -- --setting multistep

Every run is a child process with a run folder of its own, all of them sharing one compilation
cache that starts empty (``--cache``, default a new temporary folder), so the first run compiles
everything and the later ones show what a user's second run of the same command costs. Per run
the JSON holds the wall seconds the parent measured, the run's own ``timing.json`` (seconds per
phase: planes, compile, train, evaluate, checkpoint, best_launch, clip), its final evaluation on
the unseen planes (``evaluation.json``) and the versions it recorded. ``--code`` runs another
checkout's ``ppt`` (a snapshot of an earlier commit, for a before-and-after in one session).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ppt.report import write_json


def run_once(code: Path, cache: Path, run_dir: Path, train_args: list[str]) -> dict:
    """One ``python -m ppt.train`` of ``code`` into ``run_dir`` with the compilation cache ``cache``."""
    path = os.pathsep.join(filter(None, [str(code), os.environ.get("PYTHONPATH")]))  # ``code``'s ppt first
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "PYTHONPATH": path}
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "ppt.train", "--run-dir", str(run_dir), "--no-progress", *train_args],
        cwd=code, env=env, capture_output=True, text=True,
    )  # fmt: skip
    wall = time.perf_counter() - started
    if done.returncode:
        raise SystemExit(f"error: the run in {run_dir} failed ({done.returncode}): {done.stderr.strip()[-2000:]}")

    def read(name: str) -> dict:
        return json.loads((run_dir / name).read_text())

    unseen = read("evaluation.json")
    return {
        "wall_s": wall,
        "timing": read("timing.json"),
        "unseen_miss_per_throw": {t: -s["mean"] for t, s in unseen["unseen"].items()},
        "best_launch_per_throw": {t: -s["mean"] for t, s in unseen.get("unseen_best_launch", {}).items()},
        "versions": read("versions.json"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=2, help="runs in a row: the first cold, the rest warm")
    p.add_argument("--code", type=Path, default=Path(__file__).resolve().parents[1], help="the checkout to run")
    p.add_argument("--cache", type=Path, help="the compilation cache, empty at the start (default: a new folder)")
    p.add_argument("--out", type=Path, help="where the run folders go (default: a new temporary folder)")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("train_args", nargs="*", help="after --: the arguments of python -m ppt.train")
    args = p.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-main-"))
    cache = args.cache or Path(tempfile.mkdtemp(prefix="bench-main-cache-"))
    if cache.exists() and any(cache.iterdir()):
        print(f"error: --cache {cache} is not empty: the first run would not be a cold one", file=sys.stderr)
        return 2
    commit = args.code / "SOURCE_COMMIT"  # a snapshot's (tools/snapshot.sh); a checkout's versions.json says it too
    result = {
        "command": ["experiments/bench_main.py", *(sys.argv[1:] if argv is None else argv)],
        "code": str(args.code), "source_commit": commit.read_text().strip() if commit.exists() else None,
        "train_args": args.train_args, "runs": [],
    }  # fmt: skip
    for i in range(args.runs):
        record = run_once(args.code, cache, out / f"run_{i}", args.train_args)
        result["runs"].append({"cache": "cold" if i == 0 else "warm", **record})
        write_json(args.json, result)  # after every run: a cut-off benchmark keeps the runs it finished
        phases = {k: round(v, 1) for k, v in record["timing"].items()}
        print(f"run {i} ({result['runs'][-1]['cache']}): {record['wall_s']:.1f} s, {phases}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
