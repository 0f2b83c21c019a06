"""A machine that cannot render says so in one line, and training goes on without the clip."""

import ctypes
import os
import subprocess
import sys

import pytest


def _loads(library: str) -> bool:
    try:
        ctypes.CDLL(library)
    except OSError:
        return False
    return True


@pytest.mark.skipif(_loads("libOSMesa.so.8") or _loads("libOSMesa.so.6"), reason="OSMesa is installed here")
def test_osmesa_chosen_without_osmesa_is_one_warning_line(tmp_path):
    script = (
        "from ppt import render;"
        f"assert render.clip_after_training(None, None, None, None, {str(tmp_path)!r}) is None;"
        "print('training goes on')"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}  # this process's MuJoCo set it
    env.update(MUJOCO_GL="osmesa", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("\ntraining goes on"), proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr  # no "Exception ignored in GLContext.__del__" after it
    assert lines[0].startswith("warning: no clip of the throws: MUJOCO_GL=osmesa, but no OSMesa library loads here")
    assert not (tmp_path / "figures").exists()
