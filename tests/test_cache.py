"""One compilation cache for every entry point: where ``import ppt`` puts it (``python -m ppt.train``,
experiments/, the tests and their child processes), which the Makefile neither overrides nor
forgets to clean."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _env(home: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "XDG_CACHE_HOME")}
    return {**env, "HOME": str(home), **extra}


def _ppt_cache(env: dict[str, str]) -> str:
    code = "import ppt, jax; print(jax.config.jax_compilation_cache_dir)"
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.strip()


def _make(env: dict[str, str], *args: str) -> str:
    return subprocess.run(["make", "-s", "--no-print-directory", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, check=True).stdout  # fmt: skip


@pytest.mark.skipif(subprocess.run(["which", "make"], capture_output=True).returncode != 0, reason="no make")
def test_ppt_and_make_clean_name_one_cache(tmp_path):
    for extra, expected in (({}, tmp_path / ".cache" / "ppt" / "jax"), ({"XDG_CACHE_HOME": str(tmp_path / "xdg")}, tmp_path / "xdg" / "ppt" / "jax")):  # fmt: skip
        env = _env(tmp_path, **extra)
        assert _ppt_cache(env) == str(expected)
        assert f'"{expected}"' in _make(env, "-n", "clean").split("\n")[0]
        show = 'show-cache: ; @echo "[$$JAX_COMPILATION_CACHE_DIR]"'
        assert _make(env, f"--eval={show}", "show-cache").strip() == "[]"  # make's commands choose no other


def test_a_chosen_cache_wins_and_make_clean_leaves_it(tmp_path):
    env = _env(tmp_path, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "mine"))
    assert _ppt_cache(env) == str(tmp_path / "mine")
    assert str(tmp_path / "mine") not in _make(env, "-n", "clean").split("\n")[0]


@pytest.mark.skipif(not jax.config.jax_compilation_cache_dir, reason="PPT_COMPILATION_CACHE=0: no cache")
def test_the_tests_and_their_children_share_ppts_cache():
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == jax.config.jax_compilation_cache_dir
