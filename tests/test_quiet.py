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


@pytest.mark.parametrize("value", ["none", "vulkan"])
def test_a_gl_value_mujoco_refuses_is_one_warning_and_rendering_off(value, tmp_path):
    """MuJoCo raises at import for a ``MUJOCO_GL`` it does not know; ppt turns it off with one line."""
    script = (
        "import os; from ppt import render;"
        "assert os.environ['MUJOCO_GL'] == 'off';"
        f"assert render.clip_after_training(None, None, None, None, {str(tmp_path)!r}) is None;"
        "print('training goes on')"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env.update(MUJOCO_GL=value, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("training goes on"), proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[0] == (
        f"warning: MUJOCO_GL={value!r} is none of enable, enabled, on, true, 1, glfw, glx, egl, osmesa or off;"
        " rendering is off"
    ), proc.stderr
    assert len(lines) <= 2 and not (tmp_path / "figures").exists(), proc.stderr  # and the clip's own one line
