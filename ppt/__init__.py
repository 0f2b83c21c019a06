"""ppt: learning to throw paper planes, in JAX.

Importing ``mujoco.mjx`` probes for its optional Warp backend and prints "Failed to import warp"
(twice) when Warp is absent, which ppt never uses: the import happens here, once, with those two
lines dropped and anything else it prints passed on.
"""

import contextlib
import io
import sys

_WARP_PROBE = ("Failed to import warp:", "Failed to import mujoco_warp:")

if "mujoco.mjx" not in sys.modules:
    _printed = io.StringIO()
    with contextlib.redirect_stdout(_printed):
        import mujoco.mjx  # noqa: F401
    sys.stdout.writelines(line for line in _printed.getvalue().splitlines(True) if not line.startswith(_WARP_PROBE))
