"""tools/test_selection.py: the map of which tests reach which function, and the tests a mutant
gets. A map that misses a test that reaches a function would let a mutant survive that the whole
file kills, so the recording is checked on a project whose tests hide their calls behind caches
and fixtures."""

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import test_selection as ts  # noqa: E402

SOURCE = textwrap.dedent("""\
    import functools

    LIMIT = 3


    def square(x):
        return x * x


    def twice_square(x, offset=LIMIT + 1):
        def inner(y):
            return square(y) + offset

        return 2 * inner(x) - 2 * offset


    @functools.cache
    def cached_sum(n):
        return sum(square(i) for i in range(n))


    class Box:
        size = 2

        def area(self):
            return self.size * self.size


    def unused(x):
        return x + 1


    import jax  # (here, to keep the lines above as they are)


    @jax.jit
    def jitted_square(x):
        return square(x)


    def at_import(x):
        return x - 1
""")

TESTS = textwrap.dedent("""\
    import functools

    import pytest

    import mod


    @functools.cache
    def doubled():
        return mod.twice_square(3)


    @pytest.fixture(scope="module")
    def summed():
        return mod.cached_sum(4)


    def test_doubled():
        assert doubled() == 18


    def test_doubled_again():
        assert doubled() == 18


    def test_summed(summed):
        assert summed == 14


    def test_summed_again(summed):
        assert summed == 14


    def test_area():
        assert mod.Box().area() == 4


    def test_jitted():
        assert mod.jitted_square(2.0) == 4.0


    def test_jitted_again():  # a second call reuses the first one's trace
        assert mod.jitted_square(2.0) == 4.0


    FIXED = mod.at_import(3)  # at collection: no test is running


    def test_fixed():
        assert FIXED == 2
""")


def _line(text: str) -> int:
    """The 1-based line of SOURCE that holds ``text``."""
    return next(i + 1 for i, line in enumerate(SOURCE.splitlines()) if text in line)


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A module, its tests, and the map recorded from them."""
    root = tmp_path_factory.mktemp("project")
    (root / "mod.py").write_text(SOURCE)
    (root / "test_mod.py").write_text(TESTS)
    cmd = [sys.executable, str(ROOT / "tools" / "test_selection.py"), "record", "--module", "mod.py",
           "--map", "map.json", "--", "test_mod.py"]  # fmt: skip
    done = subprocess.run(cmd, cwd=root, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    return root


@pytest.mark.parametrize(
    "text, key",
    [
        ("return x * x", "square:6"),
        ("return square(y) + offset", "inner:11"),  # the innermost function
        ("return 2 * inner(x)", "twice_square:10"),
        ("def twice_square(x, offset=LIMIT + 1)", ts.EVERY_TEST),  # a default runs at import
        ("return sum(square(i)", "cached_sum:17"),  # a decorated function starts at its decorator
        ("return self.size * self.size", "area:25"),
        ("size = 2", ts.EVERY_TEST),  # a class body runs at import
        ("LIMIT = 3", ts.EVERY_TEST),
    ],
)
def test_a_line_belongs_to_the_innermost_function_whose_body_holds_it(text, key):
    assert ts.enclosing_function(ast.parse(SOURCE), _line(text)) == key


def test_the_map_counts_calls_hidden_by_caches_and_fixtures(project):

    found = json.loads((project / "map.json").read_text())
    reached, test = found["reached"], "test_mod.py::"
    assert len(found["seconds"]) == 8 and all(t >= 0 for t in found["seconds"].values())  # the order run takes
    # test_doubled_again only reads a cache that test_doubled filled, test_jitted_again a trace that
    # test_jitted made: alone, each calls square itself
    assert reached["square:6"] == sorted(test + t for t in ["test_doubled", "test_doubled_again", "test_summed",
                                                            "test_summed_again", "test_jitted", "test_jitted_again"])  # fmt: skip
    assert reached["cached_sum:17"] == [test + "test_summed", test + "test_summed_again"]  # the fixture's users
    assert reached["area:25"] == [test + "test_area"]
    assert "unused:29" not in reached
    # called at collection, by no test (beside the module's and the class's bodies, at import)
    assert reached[ts.OUTSIDE] == ["<module>:1", "Box:22", "at_import:41"]


def test_a_mutant_gets_the_tests_that_reach_its_function_and_whole_file_otherwise(project):

    reached = json.loads((project / "map.json").read_text())["reached"]
    assert ts.tests_for(SOURCE, [_line("return self.size")], reached) == ["test_mod.py::test_area"]
    assert ts.tests_for(SOURCE, [_line("return x + 1")], reached) == []  # no test calls it
    assert ts.tests_for(SOURCE, [_line("LIMIT = 3")], reached) is None
    assert ts.tests_for(SOURCE, [_line("return x - 1")], reached) is None  # runs at collection: every test
    assert ts.tests_for(SOURCE, None, reached) is None
    assert ts.changed_lines(SOURCE, SOURCE.replace("x * x", "x + x")) == [_line("return x * x")]
    assert ts.changed_lines(SOURCE, SOURCE + "\n") is None  # lines cannot be matched


def _run_mutant(project: Path, old: str, new: str) -> subprocess.CompletedProcess:
    (project / "mod.py").write_text(SOURCE.replace(old, new))
    try:
        cmd = [sys.executable, str(ROOT / "tools" / "test_selection.py"), "run", "--module", "mod.py",
               "--pristine", "pristine.py", "--map", "map.json", "--", "-q", "-p", "no:cacheprovider", "test_mod.py"]  # fmt: skip
        (project / "pristine.py").write_text(SOURCE)
        return subprocess.run(cmd, cwd=project, capture_output=True, text=True)
    finally:
        (project / "mod.py").write_text(SOURCE)


def test_run_fails_a_mutant_that_its_tests_notice_and_passes_one_no_test_reaches(project):
    caught = _run_mutant(project, "return self.size * self.size", "return self.size + self.size + 1")
    assert caught.returncode == 1 and "1 failed in" in caught.stdout, caught.stdout  # test_area alone ran
    missed = _run_mutant(project, "return x + 1", "return x - 1")
    assert missed.returncode == 0 and "no test reaches" in missed.stdout
    collected = _run_mutant(project, "return x - 1", "return x + 2")  # at collection: the whole file
    assert collected.returncode == 1 and "1 failed, 7 passed" in collected.stdout, collected.stdout
    at_import = _run_mutant(project, "size = 2", "size = 3")  # a class body: the whole file
    assert at_import.returncode == 1 and "1 failed, 4 passed" in at_import.stdout, at_import.stdout  # the 5th test


def test_recording_refuses_a_map_when_another_profiler_took_the_hook(tmp_path):
    (tmp_path / "mod.py").write_text(SOURCE)
    (tmp_path / "test_mod.py").write_text("import sys\n\nimport mod\n\n\ndef test_a():\n    sys.setprofile(None)\n"
                                          "    assert mod.square(2) == 4\n")  # fmt: skip
    cmd = [sys.executable, str(ROOT / "tools" / "test_selection.py"), "record", "--module", "mod.py",
           "--map", "map.json", "--", "test_mod.py"]  # fmt: skip
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 1 and "another profiler" in done.stderr and not (tmp_path / "map.json").exists()


def test_a_map_is_recorded_again_when_the_module_or_its_tests_change(tmp_path, monkeypatch):
    import mutation

    monkeypatch.setattr(mutation, "WORK", tmp_path)
    module = tmp_path / "pristine" / "ppt" / "learn" / "replay.py"
    tests = tmp_path / "tree" / mutation.MODULES["replay"]
    for path, text in ((module, SOURCE), (tests, TESTS)):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    assert not mutation.recorded_on_pristine("replay")  # no map yet
    mutation.reach_map("replay").write_text(json.dumps({"source_sha256": ts.source_hash(module, tests)}))
    assert mutation.recorded_on_pristine("replay")
    tests.write_text(TESTS + "\n\ndef test_new():\n    pass\n")  # a test added to kill a survivor
    assert not mutation.recorded_on_pristine("replay")
