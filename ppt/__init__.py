"""ppt: learning to throw paper planes, in JAX.

Importing ``mujoco.mjx`` probes for its optional Warp backend and prints "Failed to import warp"
(twice) when Warp is absent, which ppt never uses: the import happens here, once, with those two
lines dropped and anything else it prints passed on.
"""

import contextlib
import io
import os
import sys
from pathlib import Path

from ppt.allocator import tune_malloc

tune_malloc()  # before JAX allocates anything (see ppt.allocator)

_WARP_PROBE = ("Failed to import warp:", "Failed to import mujoco_warp:")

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
