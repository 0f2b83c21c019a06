"""ppt: learning to throw paper planes, in JAX.

Importing ``mujoco.mjx`` probes for its optional Warp backend and prints "Failed to import warp"
(twice) when Warp is absent, which ppt never uses: the import happens here, once, with those two
lines dropped and anything else it prints passed on.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when it is imported, so the default is set here
first: EGL, else OSMesa, whichever library loads (``ppt.render`` draws offscreen with it). A machine
with neither keeps MuJoCo's own default, and only rendering fails.
"""

import contextlib
import ctypes
import io
import os
import sys
from pathlib import Path

from ppt.allocator import tune_malloc

tune_malloc()  # before JAX allocates anything (see ppt.allocator)

_WARP_PROBE = ("Failed to import warp:", "Failed to import mujoco_warp:")


def _gl_backend() -> str | None:
    """The first of EGL and OSMesa whose library loads here (a dlopen, no subprocess)."""
    for backend, library in (("egl", "libEGL.so.1"), ("osmesa", "libOSMesa.so.8"), ("osmesa", "libOSMesa.so.6")):
        with contextlib.suppress(OSError):
            ctypes.CDLL(library)
            return backend
    return None


# The values MuJoCo accepts (its rendering/classic/gl_context.py); any other makes ``import mujoco`` raise.
_GL_VALUES = ("", "enable", "enabled", "on", "true", "1", "glfw", "glx", "egl", "osmesa")
_GL_OFF = ("disable", "disabled", "off", "false", "0")


def _checked_gl(value: str) -> str:
    """``MUJOCO_GL`` as MuJoCo will take it: a value it refuses (``none``, a typo) is one warning and
    ``off``, so ppt imports and only rendering is left out."""
    if value.lower().strip() in _GL_VALUES + _GL_OFF or not sys.platform.startswith("linux"):
        return value
    print(f"warning: MUJOCO_GL={value!r} is none of {', '.join(v for v in _GL_VALUES if v)} or off;"
          " rendering is off", file=sys.stderr)  # fmt: skip
    return "off"


if "mujoco" not in sys.modules and "MUJOCO_GL" in os.environ:
    os.environ["MUJOCO_GL"] = _checked_gl(os.environ["MUJOCO_GL"])
if sys.platform.startswith("linux") and "mujoco" not in sys.modules and "MUJOCO_GL" not in os.environ:
    if (_backend := _gl_backend()) is not None:
        os.environ["MUJOCO_GL"] = _backend

if "mujoco.mjx" not in sys.modules:
    _printed = io.StringIO()
    with contextlib.redirect_stdout(_printed):
        import mujoco.mjx  # noqa: F401
    sys.stdout.writelines(line for line in _printed.getvalue().splitlines(True) if not line.startswith(_WARP_PROBE))

# Every entry point (python -m ppt.train, experiments/, a notebook) compiles each program once per
# machine: JAX's persistent compilation cache, unless the user chose a directory or turned it off.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ and os.environ.get("PPT_COMPILATION_CACHE", "1") != "0":
    import jax

    if jax.config.jax_compilation_cache_dir is None:
        _cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ppt" / "jax"
        jax.config.update("jax_compilation_cache_dir", str(_cache))
