"""Mutation check of the learner's modules, the VAE, the oracle, the host loop and the trainer's
wiring: ``make mutation [ARGS="--modules replay task"]``.

For each module (``ppt/learn/<name>.py``, or ``SOURCES``' path) cosmic-ray plants one fault at a time (an
operator swapped, a comparison turned, a number changed, a condition negated) and runs that module's fast tests; a
fault no test notices is a *survivor*. Only the tests that reach the function a fault is in run
(``tools/test_selection.py`` records once, on the unmutated code, which test reaches which
function); ``--all-tests`` runs the whole test file for every mutant instead. Cosmic-ray edits the files it mutates, so everything runs
in a scratch copy of the tree (``.cache/mutation/tree``): an interrupted run never leaves a
mutant in the checkout. Results: ``.cache/mutation/<module>.json`` (every survivor with its
line, operator and diff) and a summary on stdout; ``docs/testing.md`` keeps the reasons. A run
takes hours for the larger modules: Ctrl-C writes what finished (the rest ``pending``), and
``--resume`` continues each session where it stopped. ``--workers N`` tests N mutants at a time,
each in its own copy of the tree (cosmic-ray's HTTP workers), for the machine's N cores.

The operators are a focused set (arithmetic +-*/ swaps, & and |, comparisons against their
negation and boundary, numbers, booleans, ``not``, and/or, loops run zero times): the rest of
cosmic-ray's operators (bit shifts, ``**``, ``is``) make mutants that only crash.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import test_selection  # tools/, beside this script

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / ".cache" / "mutation"
HTTP_LIMIT = 300.0  # seconds: the HTTP distributor's request limit (aiohttp's default), one mutant's whole test
LEARNER_TESTS = " ".join(
    f"tests/learn/test_{name}.py" for name in ("observation", "relabel", "bank", "updates", "evaluation", "learner")
)
# Each module's tests: one file, or several separated by spaces.
MODULES = {
    "replay": "tests/learn/test_replay.py",
    "task": "tests/learn/test_task.py",
    "sac": "tests/learn/test_sac.py",
    # learner.py's pieces, split into modules of one job each: their tests reach one another's code.
    **dict.fromkeys(("observation", "relabel", "bank", "updates", "evaluation", "learner"), LEARNER_TESTS),
    "residual": "tests/learn/test_residual.py",
    "vae": "tests/learn/test_vae.py",
    "oracle": "tests/test_oracle.py",
    # run_chunks, the logs and the keys are reached through a training run's tests.
    "host": "tests/test_host.py tests/test_train.py",
    "train": "tests/test_train.py",  # the trainer's wiring: fleets, Runner, resume, the final evaluation
}
# Where a module is not ppt/learn/<name>.py.
SOURCES = {"oracle": "ppt/oracle.py", "host": "ppt/host.py", "train": "ppt/train.py"}
KEEP = re.compile(
    r"core/(ReplaceBinaryOperator_(Add|Sub|Mul|Div)_(Add|Sub|Mul|Div)"
    r"|ReplaceBinaryOperator_BitOr_BitAnd|ReplaceBinaryOperator_BitAnd_BitOr"
    r"|ReplaceComparisonOperator_(Eq_NotEq|NotEq_Eq|Lt_LtE|LtE_Lt|Gt_GtE|GtE_Gt|Lt_GtE|GtE_Lt|Gt_LtE|LtE_Gt)"
    r"|NumberReplacer|ReplaceTrueWithFalse|ReplaceFalseWithTrue|AddNot|ReplaceAndWithOr|ReplaceOrWithAnd"
    r"|ZeroIterationForLoop|ReplaceUnaryOperator_.*)$"
)


def source(module: str) -> str:
    """``module``'s file, relative to the tree."""
    return SOURCES.get(module, f"ppt/learn/{module}.py")


def test_files(module: str) -> list[str]:
    return MODULES[module].split()


def _bin(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=cwd, check=True, capture_output=True, text=True)


def copy_tree(dest: Path) -> None:
    """The checkout's tracked and untracked (not ignored) files, as they are now."""
    if dest.exists():
        shutil.rmtree(dest)
    files = _run("git", "ls-files", "-co", "--exclude-standard", cwd=ROOT).stdout.split()
    for name in files:
        source = ROOT / name
        if source.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dest / name)


def copy_modules(source_tree: Path, dest: Path) -> None:
    """The mutated modules' files from one tree to another. ``WORK/pristine`` keeps them as copied:
    Ctrl-C during a mutant's tests can leave that mutant in the tree, and a resumed session must
    start from the unmutated code."""
    for module in MODULES:
        (dest / source(module)).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source_tree / source(module), dest / source(module))


def excluded_operators() -> list[str]:
    names = _run(_bin("cosmic-ray"), "operators", cwd=ROOT).stdout.split()
    return [f"^{re.escape(n)}$" for n in names if not KEEP.match(n)]


def trees(workers: int) -> list[Path]:
    """One scratch tree per worker: ``WORK/tree`` (where the session lives), then ``WORK/tree-1``..."""
    return [WORK / "tree"] + [WORK / f"tree-{i}" for i in range(1, workers)]


def pristine_module(module: str) -> Path:
    """``module``'s unmutated code, as this run copied it."""
    return WORK / "pristine" / source(module)


def reach_map(module: str) -> Path:
    """Where ``module``'s map of which tests reach which of its functions is kept."""
    return WORK / f"{module}-tests.json"


def test_command(module: str, select: bool) -> str:
    """The command that tests a mutant of ``module``: only the tests that reach the function it
    changes (``tools/test_selection.py``), or with ``select`` off the whole test file."""
    pytest_args = f"-q -p no:cacheprovider -p no:xdist {' '.join(test_files(module))}"
    if not select:
        return f"{sys.executable} -m pytest -x {pytest_args}"
    return (
        f"{sys.executable} tools/test_selection.py run --module {source(module)} --pristine {pristine_module(module)} "
        f"--map {reach_map(module)} -- {pytest_args}"
    )


def recorded_on_pristine(module: str) -> bool:
    """Whether ``module``'s map was recorded on the unmutated code and the tests of this run."""
    path = reach_map(module)
    now = test_selection.source_hash(pristine_module(module), *(WORK / "tree" / t for t in test_files(module)))
    return path.is_file() and json.loads(path.read_text()).get("source_sha256") == now


def record_reach(tree: Path, module: str) -> None:
    """Run ``module``'s tests once, unmutated, noting which tests reach which function."""
    done = subprocess.run(
        [sys.executable, "tools/test_selection.py", "record", "--module", source(module),
         "--map", str(reach_map(module)), "--", *test_files(module)], cwd=tree, capture_output=True, text=True,
    )  # fmt: skip
    if done.returncode:
        why = (done.stderr.strip().splitlines() or [f"status {done.returncode}"])[-1]
        raise SystemExit(f"error: recording which tests reach {module}'s functions failed: {why}")


def write_config(tree: Path, module: str, timeout: float, urls: list[str], select: bool = True) -> Path:
    """Cosmic-ray's config: mutants tested in ``tree`` itself, or (``urls``) by the HTTP workers there."""
    config = tree / f"mutation-{module}.toml"
    excluded = ", ".join(json.dumps(e) for e in excluded_operators())
    distributor = (
        f'name = "http"\n\n[cosmic-ray.distributor.http]\nworker-urls = {json.dumps(urls)}'
        if urls
        else 'name = "local"'
    )
    config.write_text(
        f'[cosmic-ray]\nmodule-path = "{source(module)}"\ntimeout = {timeout}\nexcluded-modules = []\n'
        f'test-command = "{test_command(module, select)}"\n\n'
        f"[cosmic-ray.distributor]\n{distributor}\n\n"
        f"[cosmic-ray.filters.operators-filter]\nexclude-operators = [{excluded}]\n"
    )
    return config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_workers(worker_trees: list[Path]) -> tuple[list[subprocess.Popen], list[str]]:
    """An HTTP worker in each tree (each mutates and tests its own copy), and their URLs."""
    procs, urls = [], []
    for tree in worker_trees:
        port = _free_port()
        procs.append(subprocess.Popen(
            [_bin("cosmic-ray"), "http-worker", "--port", str(port)], cwd=tree,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        ))  # fmt: skip  # its own session: a terminal's Ctrl-C reaches this process, which stops it
        urls.append(f"http://127.0.0.1:{port}")
    for url in urls:  # ready once it accepts connections
        port = int(url.rsplit(":", 1)[1])
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise SystemExit(f"error: the mutation worker at {url} did not start") from None
                time.sleep(0.2)
    return procs, urls


def survivors(tree: Path, session: Path) -> tuple[list[dict], dict]:
    """Survivors and outcome counts from a session's database."""
    dump = _run(_bin("cosmic-ray"), "dump", str(session), cwd=tree).stdout
    found, counts = [], {}
    for line in dump.splitlines():
        item, result = json.loads(line)
        if result is None:
            counts["pending"] = counts.get("pending", 0) + 1
            continue
        outcome = result["test_outcome"] if result["worker_outcome"] == "normal" else result["worker_outcome"]
        counts[outcome] = counts.get(outcome, 0) + 1
        if outcome == "survived":
            for m in item["mutations"]:
                found.append({
                    "line": m["start_pos"][0], "operator": m["operator_name"], "occurrence": m["occurrence"],
                    "diff": result.get("diff", ""),
                })  # fmt: skip
    return found, counts


def _interruptible(command: list[str], tree: Path) -> int:
    """``command``'s exit status; 130 where Ctrl-C stopped it (or this process while it ran)."""
    try:
        code = subprocess.run(command, cwd=tree, capture_output=command[1] == "baseline").returncode
    except KeyboardInterrupt:
        return 130
    return 130 if code == -signal.SIGINT else code


def mutate(
    module: str, tree: Path, timeout: float, resume: bool = False, urls: list[str] = (), select: bool = True
) -> dict:
    """Run (or, with ``resume``, continue) ``module``'s session, its mutants tested in ``tree`` or by
    the workers at ``urls``; its results are written even when the run is interrupted (Ctrl-C): the
    mutants not reached count as ``pending``."""
    session = WORK / f"{module}.sqlite"
    started = time.perf_counter()
    if select and not recorded_on_pristine(module):
        print(f"  recording which of {MODULES[module]} reach which function ...", flush=True)
        record_reach(tree, module)
    config = write_config(tree, module, timeout, list(urls), select)
    if not (resume and session.is_file()):
        session.unlink(missing_ok=True)
        _run(_bin("cosmic-ray"), "init", str(config), str(session), cwd=tree)
        _run(_bin("cr-filter-operators"), str(session), str(config), cwd=tree)
        _run(_bin("cr-filter-pragma"), str(session), cwd=tree)
    code = _interruptible([_bin("cosmic-ray"), "baseline", str(config)], tree)
    if code not in (0, 130):
        raise SystemExit(f"error: the unmutated tests of {module} fail (status {code}); fix them first")
    if not code:  # Ctrl-C reaches cosmic-ray too, which may exit first (status 130) or be stopped by it
        code = _interruptible([_bin("cosmic-ray"), "exec", str(config), str(session)], tree)
        if code not in (0, 130):
            raise SystemExit(f"error: cosmic-ray exec failed with status {code}")
    interrupted = code != 0
    found, counts = survivors(tree, session)
    result = {"module": module, "tests": MODULES[module], "selected": select, "seconds": time.perf_counter() - started}
    result.update(counts=counts, survivors=found, interrupted=interrupted)
    (WORK / f"{module}.json").write_text(json.dumps(result, indent=2))
    if interrupted:
        raise KeyboardInterrupt
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modules", nargs="+", choices=list(MODULES), default=list(MODULES))
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per mutant's test run")
    p.add_argument(
        "--all-tests",
        action="store_true",
        help="test every mutant against its whole test file, not only the tests that reach it",
    )
    p.add_argument("--workers", type=int, default=1, help="mutants tested at a time, each in its own tree")
    p.add_argument(
        "--resume", action="store_true", help="continue each module's interrupted session (on the tree it started from)"
    )
    args = p.parse_args(argv)
    if args.workers < 1:
        raise SystemExit(f"error: --workers must be at least 1, got {args.workers}")
    if args.workers > 1 and args.timeout >= HTTP_LIMIT:
        args.timeout = HTTP_LIMIT - 20.0  # a worker's answer must come within the HTTP request's limit
    WORK.mkdir(parents=True, exist_ok=True)
    tree, *others = trees(args.workers)
    if not (args.resume and tree.is_dir()):
        copy_tree(tree)
        copy_modules(tree, WORK / "pristine")
    elif not all(pristine_module(m).is_file() for m in MODULES):
        raise SystemExit(f"error: {WORK / 'pristine'} lacks the unmutated modules; start afresh (without --resume)")
    for other in others:
        if not (args.resume and other.is_dir()):  # a fresh run gives every worker today's tree
            shutil.rmtree(other, ignore_errors=True)
            shutil.copytree(tree, other)
    for t in (tree, *others):
        copy_modules(WORK / "pristine", t)
    procs, urls = start_workers([tree, *others]) if others else ([], [])
    try:
        return run_modules(args, tree, urls)
    finally:
        for proc in procs:
            stop_worker(proc)


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux's /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def stop_worker(proc: subprocess.Popen) -> None:
    """Stop an HTTP worker and the mutant's tests it runs (cosmic-ray starts each test command in a
    session of its own, so only its group reaches pytest); ``--resume`` restores their trees."""
    for child in _children(proc.pid):
        with contextlib.suppress(ProcessLookupError):  # it may have ended meanwhile
            os.killpg(child, signal.SIGKILL)
    proc.kill()
    proc.wait()


def run_modules(args: argparse.Namespace, tree: Path, urls: list[str]) -> int:
    for module in args.modules:
        print(f"mutating {source(module)} against {MODULES[module]} ...", flush=True)
        try:
            r = mutate(module, tree, args.timeout, args.resume, urls, select=not args.all_tests)
        except KeyboardInterrupt:
            print(f"interrupted: {module}'s session so far is in {WORK / module}.json; --resume continues it")
            return 130
        print(f"  {r['counts']} in {r['seconds']:.0f} s; survivors:", flush=True)
        for s in r["survivors"]:
            print(f"    line {s['line']}: {s['operator']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
