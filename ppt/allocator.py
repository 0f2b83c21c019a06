"""glibc malloc settings for XLA's CPU runtime, applied in-process so every entry point gets them.

XLA's CPU runtime allocates and frees buffers of megabytes every step. With glibc's defaults each
large block is its own ``mmap`` and goes back to the kernel when freed (and the heap top is
trimmed), so every step page-faults its buffers in again: on a 2-vCPU VM a third of the CPU time
went to the kernel and a training step ran 45% faster with the thresholds raised (docs/benchmarks.md).
Setting the ``MALLOC_*_`` environment variables does the same but only for processes started with
them; ``mallopt`` changes the running process's allocator, before JAX allocates anything large.
A variable the user set wins (glibc read it at start), ``PPT_TUNE_MALLOC=0`` keeps glibc's
defaults (for measuring the difference), and a non-glibc C library is left alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

# mallopt parameter numbers (glibc's malloc.h) and ppt's values: blocks under 32 MiB come from the
# heap, and up to 2 GiB of free heap top (the most an int can say) stays mapped, grown 256 MiB at a time.
SETTINGS = {
    "MALLOC_TRIM_THRESHOLD_": (-1, 2**31 - 1),
    "MALLOC_TOP_PAD_": (-2, 256 << 20),
    "MALLOC_MMAP_THRESHOLD_": (-3, 32 << 20),
}


def tune_malloc(environ: os._Environ | dict = os.environ) -> dict[str, int]:
    """Apply ``SETTINGS`` with ``mallopt`` where the environment does not set them; returns what
    was applied (empty where the C library is not glibc or ``PPT_TUNE_MALLOC=0``)."""
    if environ.get("PPT_TUNE_MALLOC", "1") == "0":
        return {}
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018  (glibc only: musl and macOS have no such symbol)
    except (OSError, AttributeError, TypeError):
        return {}
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    applied = {}
    for variable, (param, value) in SETTINGS.items():
        if variable not in environ and mallopt(param, value) == 1:
            applied[variable] = value
    return applied
