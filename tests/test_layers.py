"""ppt's three layers import only downwards: ``ppt.sim`` (the simulator) nothing of ppt outside it,
``ppt.learn`` (the learner) only itself and ``ppt.sim``, and the programs (every other module of
``ppt``, ``ppt.envs`` included) anything. Every import statement counts, those inside functions too."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "ppt"
ALLOWED = {"sim": {"sim"}, "learn": {"sim", "learn"}, "programs": {"sim", "learn", "programs"}}


def layer(module: str) -> str:
    """The layer of a dotted module name of ppt: ``ppt.sim.*``, ``ppt.learn.*`` or the programs."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ("sim", "learn") else "programs"


def module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(tree: ast.AST, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, dotted name) of every ppt module an import statement names, relative ones resolved;
    ``from A import b`` names ``A.b`` (b may be a submodule)."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            source = ".".join([*base, *([node.module] if node.module else [])])
            found += [(node.lineno, f"{source}.{a.name}") for a in node.names]
    return [(line, name) for line, name in found if name == "ppt" or name.startswith("ppt.")]


def back_imports(root: Path) -> list[str]:
    """Every import of a package tree at ``root`` (laid out as ppt) that runs up a layer."""
    faults = []
    for path in sorted(root.rglob("*.py")):
        module = module_name(path, root)
        tree = ast.parse(path.read_text(), filename=str(path))
        for line, name in imported(tree, module, path.name == "__init__.py"):
            if layer(name) not in ALLOWED[layer(module)]:
                faults.append(f"{path.relative_to(root.parent)}:{line}: {layer(module)} module {module} imports {name}")
    return faults


def test_no_import_runs_back_up_a_layer():
    assert (PACKAGE / "sim").is_dir() and (PACKAGE / "learn").is_dir()
    assert back_imports(PACKAGE) == []


def test_the_check_catches_back_imports(tmp_path):
    """A planted tree: each kind of back-import is reported, the allowed ones are not."""
    root = tmp_path / "ppt"
    files = {
        "__init__.py": "from ppt.sim import plane\nfrom ppt.learn import vae\n",
        "host.py": "from ppt.learn.learner import make_train\nfrom ppt import checkpoint\n",
        "sim/__init__.py": "",
        "sim/plane.py": "import numpy\nfrom ppt.sim.rotation import quat_to_mat\nfrom . import rotation\n",
        "sim/throw.py": "from ppt.learn import task\n",
        "sim/model.py": "def f():\n    import ppt.config\n",
        "sim/fluid.py": "import ppt\n",
        "learn/__init__.py": "",
        "learn/vae.py": "from ppt.sim.throw import TRAJECTORY_FEATURES\nfrom ppt.learn import sac\n",
        "learn/learner.py": "from ..config import TrainConfig\n",
        "learn/sac.py": "from ppt import host\n",
    }
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    assert back_imports(root) == [
        "ppt/learn/learner.py:1: learn module ppt.learn.learner imports ppt.config.TrainConfig",
        "ppt/learn/sac.py:1: learn module ppt.learn.sac imports ppt.host",
        "ppt/sim/fluid.py:1: sim module ppt.sim.fluid imports ppt",
        "ppt/sim/model.py:2: sim module ppt.sim.model imports ppt.config",
        "ppt/sim/throw.py:1: sim module ppt.sim.throw imports ppt.learn.task",
    ]


def test_no_two_program_modules_import_each_other():
    """Data flows one way among the programs too: no module imports one that imports it (as
    ``ppt.render`` and ``ppt.train`` once did, through a function-level import)."""
    graph = {}
    for path in PACKAGE.rglob("*.py"):
        name = module_name(path, PACKAGE)
        names = imported(ast.parse(path.read_text()), name, path.name == "__init__.py")
        graph[name] = {n for _, n in names}

    def imports(a: str, b: str) -> bool:  # a names module b or something inside it
        return any(n == b or n.startswith(b + ".") for n in graph[a])

    cycles = [
        (a, b) for a in graph for b in graph if a < b and a != "ppt" and b != "ppt" and imports(a, b) and imports(b, a)
    ]
    assert not cycles, cycles
