"""What ``import ppt`` sets up for every entry point: the compilation cache and malloc's settings."""

import os
import subprocess
import sys
from pathlib import Path

PROBE = "import ppt, jax; print(jax.config.jax_compilation_cache_dir)"


def _import_ppt(tmp_path, **env) -> str:
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION", "PPT_", "XDG_CACHE"))}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**base, "XDG_CACHE_HOME": str(tmp_path), **env},
                         capture_output=True, text=True, check=True)  # fmt: skip
    return out.stdout.strip().splitlines()[-1]


def test_every_entry_point_gets_a_persistent_compilation_cache(tmp_path):
    assert _import_ppt(tmp_path) == str(tmp_path / "ppt" / "jax")
    assert _import_ppt(tmp_path, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "mine")) == str(tmp_path / "mine")
    assert _import_ppt(tmp_path, PPT_COMPILATION_CACHE="0") == "None"


ROOT = Path(__file__).resolve().parents[1]


def test_installing_ppt_prints_no_warning(tmp_path):
    """``pip install -e .`` (make's venv step) builds ppt quietly: no setuptools deprecation (a licence as a
    TOML table) or editable-install notice. ``--target`` installs beside the test's environment, not into it."""
    out = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--quiet", "--target", str(tmp_path), "-e", str(ROOT)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "warn" not in (out.stdout + out.stderr).lower(), out.stdout + out.stderr
    (info,) = tmp_path.glob("ppt-*.dist-info")
    assert "License-Expression: Apache-2.0" in (info / "METADATA").read_text()
