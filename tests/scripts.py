"""Shared pieces of the tests of experiments/ scripts: a script imported as it imports its siblings
when run, and its artefacts read back."""

from __future__ import annotations

import importlib
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))  # as when run as a script: results.py imports sweep


def script(name: str):
    return importlib.import_module(name)


def finite(*values) -> bool:
    return all(math.isfinite(x) for v in values for x in np.asarray(v, dtype=float).ravel())


def read_json(path: Path) -> dict:
    assert path.is_file(), path
    return json.loads(path.read_text())
