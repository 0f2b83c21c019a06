"""What ``import ppt`` sets up for every entry point: the compilation cache and malloc's settings."""

import os
import subprocess
import sys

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
