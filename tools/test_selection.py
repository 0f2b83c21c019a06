"""Which tests reach which function of a module, and the tests a mutant of it needs.

A mutant changes one function; a test that never calls that function cannot notice it. So
``record`` runs a module's tests once on the unmutated code, noting for every test the functions
of the module it entered (``sys.setprofile``), and ``run`` (cosmic-ray's test command) finds the
function a mutant changed and runs only the tests that entered it, with ``pytest -x``.

What makes the map a safe over-estimate: each test is recorded as if it ran alone. JAX's trace
and compile caches and the tree's module-level ``functools`` caches are cleared before it, so a
function that a cached program or an earlier test's result would have skipped is still entered
and noted; a fixture's calls count for every test that uses it. A change outside every function
body (module level, a class body, a signature's defaults, a decorator), in a function called at
collection, or whose lines cannot be matched gets the whole test file. Not seen: caches kept
elsewhere (a method's ``lru_cache``, a memo on a shared object), and a fixture requested with
``request.getfixturevalue`` after another test set it up.

    python tools/test_selection.py record --module ppt/learn/learner.py --map MAP -- TESTFILE
    python tools/test_selection.py run --module ppt/learn/learner.py --pristine FILE --map MAP -- PYTEST_ARGS
"""

from __future__ import annotations

import argparse
import ast
import functools
import hashlib
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

EVERY_TEST = "*"  # the map's key for "changed outside any function body"
OUTSIDE = "<outside tests>"  # calls at import, collection or parametrization: no test of its own


def function_key(name: str, first_line: int) -> str:
    """A function's key: its name and first line, as its code object names them (the first
    decorator's line for a decorated function)."""
    return f"{name}:{first_line}"


def enclosing_function(tree: ast.Module, line: int) -> str:
    """The key of the innermost function whose body holds ``line``, or ``EVERY_TEST`` where no body
    does (module level, a class body, a signature, a decorator). Lambdas and comprehensions count
    as part of the function that builds them: it runs whenever they are made."""
    holding = [
        node
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.body[0].lineno <= line <= node.end_lineno
    ]
    if not holding:
        return EVERY_TEST
    inner = max(holding, key=lambda node: node.body[0].lineno)  # a nested body starts inside its parent's
    return function_key(inner.name, min([inner.lineno] + [d.lineno for d in inner.decorator_list]))


def source_hash(*paths: Path) -> str:
    """The files' SHA-256: a map belongs to the module and the tests it was recorded on."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.read_bytes())
    return digest.hexdigest()


def changed_lines(pristine: str, mutated: str) -> list[int] | None:
    """The 1-based lines of ``pristine`` that ``mutated`` changes; ``None`` where the line count
    differs (lines could not be matched)."""
    a, b = pristine.splitlines(), mutated.splitlines()
    if len(a) != len(b):
        return None
    return [i + 1 for i, (x, y) in enumerate(zip(a, b, strict=True)) if x != y]


def tests_for(source: str, lines: list[int] | None, reached: dict[str, list[str]]) -> list[str] | None:
    """The tests that a change of ``lines`` of ``source`` needs: those that entered the functions
    holding them; ``None`` for the whole file."""
    if lines is None:
        return None
    tree = ast.parse(source)
    selected: set[str] = set()
    for line in lines:
        key = enclosing_function(tree, line)
        if key == EVERY_TEST or key in reached.get(OUTSIDE, []):  # runs at import or collection
            return None
        selected.update(reached.get(key, []))
    return sorted(selected)


class Recorder:
    """A pytest plugin: the functions of ``module`` each test entered, run as if alone."""

    def __init__(self, module: Path, root: Path):
        self.module, self.root = str(module.resolve()), str(root.resolve())
        self.is_module: dict[str, bool] = {}  # code file name -> whether it is the module
        self.calls: dict[str, set[str]] = {}  # a test's or a fixture's own calls
        self.fixtures: dict[str, list[str]] = {}
        self.context: list[str] = []
        self.seconds: dict[str, float] = {}  # each test's setup, call and teardown
        self.broken: list[str] = []  # tests during which another profiler replaced the hook

    def _profile(self, frame, event, _arg):
        if event != "call":
            return
        code = frame.f_code
        name = code.co_filename
        if name not in self.is_module:
            self.is_module[name] = os.path.realpath(name) == self.module
        if self.is_module[name]:
            key = function_key(code.co_name, code.co_firstlineno)
            for context in self.context or [OUTSIDE]:  # a fixture's calls count for the test it runs in too
                self.calls.setdefault(context, set()).add(key)

    def install(self) -> None:
        sys.setprofile(self._profile)
        threading.setprofile(self._profile)

    def pytest_sessionstart(self, session):
        self.install()

    def pytest_collection_modifyitems(self, session, config, items):
        self.install()  # a plugin or an imported test module may have set a profiler of its own

    @pytest.hookimpl(trylast=True)
    def pytest_runtest_teardown(self, item, nextitem):
        if sys.getprofile() != self._profile:  # something replaced the hook during the test
            self.broken.append(item.nodeid)
            self.install()

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_setup(self, item):
        """Before the test's fixtures: every cache that could let it skip a call is emptied."""
        import jax

        jax.clear_caches()
        for mod in list(sys.modules.values()):  # the tree's own functools caches (tests and library)
            if os.path.realpath(getattr(mod, "__file__", None) or "/").startswith(self.root + os.sep):
                for value in vars(mod).values():
                    if isinstance(value, functools._lru_cache_wrapper):
                        value.cache_clear()
        self.fixtures[item.nodeid] = list(item.fixturenames)

    @pytest.hookimpl(wrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        self.context.append(item.nodeid)
        try:
            return (yield)
        finally:
            self.context.pop()

    @pytest.hookimpl(wrapper=True)
    def pytest_fixture_setup(self, fixturedef, request):
        self.context.append(f"fixture:{fixturedef.argname}")
        try:
            return (yield)
        finally:
            self.context.pop()

    def pytest_runtest_logreport(self, report):
        self.seconds[report.nodeid] = self.seconds.get(report.nodeid, 0.0) + report.duration

    def reached(self) -> dict[str, list[str]]:
        """Function key -> the tests that entered it, their fixtures' calls included; calls made
        outside every test are under ``OUTSIDE``."""
        out: dict[str, set[str]] = {}
        for test, fixtures in self.fixtures.items():
            keys = set(self.calls.get(test, ()))
            for f in fixtures:
                keys |= self.calls.get(f"fixture:{f}", set())
            for key in keys:
                out.setdefault(key, set()).add(test)
        out[OUTSIDE] = self.calls.get(OUTSIDE, set())
        return {k: sorted(v) for k, v in sorted(out.items())}


def record(module: Path, out: Path, pytest_args: list[str]) -> int:
    """Run the tests once, unmutated, and write the map ``{function key: [test ids]}``."""
    recorder = Recorder(module, Path.cwd())
    code = pytest.main(["-p", "no:cacheprovider", "-p", "no:xdist", "-q", *pytest_args], plugins=[recorder])
    sys.setprofile(None)
    threading.setprofile(None)
    if code != 0:
        print(f"error: the unmutated tests fail (status {code}); no map written", file=sys.stderr)
        return int(code)
    if recorder.broken or not any(recorder.is_module.values()):
        what = f"another profiler replaced the hook during {recorder.broken[0]}" if recorder.broken else (
            f"no test ran code of {module} (is it imported from elsewhere?)")  # fmt: skip
        print(f"error: {what}; no map written", file=sys.stderr)
        return 1
    tests = [Path(a) for a in pytest_args if a.endswith(".py")]
    found = {"module": str(module), "source_sha256": source_hash(module, *tests), "reached": recorder.reached()}
    out.write_text(json.dumps({**found, "seconds": recorder.seconds}, indent=1))
    return 0


def run(module: Path, pristine: Path, map_path: Path, pytest_args: list[str]) -> int:
    """Cosmic-ray's test command: the tests that reach the mutated function (all of ``pytest_args``'
    files where the change is outside every function), ``pytest -x``; 0 where no test reaches it."""
    source = pristine.read_text()
    found = json.loads(map_path.read_text())
    reached, seconds = found["reached"], found.get("seconds", {})
    lines = changed_lines(source, module.read_text())
    selected = tests_for(source, lines, reached) if lines else None  # unchanged (the baseline): all
    if selected == []:
        print(f"no test reaches the function changed at lines {lines}: survived")
        return 0
    options = [a for a in pytest_args if not a.endswith(".py")]  # the test files' names end in .py
    files = [a for a in pytest_args if a.endswith(".py")]
    # the quickest first: a mutant that a test notices stops at its first failure (-x)
    targets = files if selected is None else sorted(selected, key=lambda t: seconds.get(t, 0.0))
    code = subprocess.run([sys.executable, "-m", "pytest", "-x", *options, *targets]).returncode
    if code in (4, 5) and selected is not None:  # a test id the map names is gone: not a kill
        print("the map names tests that no longer exist: the whole file instead", flush=True)
        code = subprocess.run([sys.executable, "-m", "pytest", "-x", *options, *files]).returncode
    return code


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("command", choices=["record", "run"])
    p.add_argument("--module", type=Path, required=True, help="the mutated module, relative to the tree")
    p.add_argument("--map", type=Path, required=True, help="the function -> tests map (JSON)")
    p.add_argument("--pristine", type=Path, help="the unmutated module (run)")
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    args = p.parse_args(argv[:split])
    args.pytest_args = argv[split + 1 :]  # after --: the test file and pytest's options
    if args.command == "record":
        return record(args.module, args.map, args.pytest_args)
    if args.pristine is None:
        p.error("run needs --pristine")
    return run(args.module, args.pristine, args.map, args.pytest_args)


if __name__ == "__main__":
    sys.exit(main())
