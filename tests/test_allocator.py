import subprocess
import sys

import pytest

from ppt import allocator
from ppt.allocator import SETTINGS, tune_malloc

glibc = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")

# In a fresh interpreter: how many bytes a 16 MiB malloc adds to the mmapped total, before and after.
PROBE = """
import ctypes, importlib.util, sys
spec = importlib.util.spec_from_file_location("allocator", sys.argv[1])  # not through ppt/__init__, which tunes
allocator = importlib.util.module_from_spec(spec)
spec.loader.exec_module(allocator)
libc = ctypes.CDLL(None)
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost").split()]
libc.mallinfo2.restype = Info
libc.malloc.restype = ctypes.c_void_p
def mapped_by_malloc():
    before = libc.mallinfo2().hblkhd
    libc.malloc(16 << 20)
    return libc.mallinfo2().hblkhd - before
untuned = mapped_by_malloc()
applied = allocator.tune_malloc({})
print(untuned, mapped_by_malloc(), len(applied))
"""


@glibc
def test_large_blocks_come_from_the_heap_once_tuned():
    env = {"PATH": "/usr/bin:/bin"}  # no MALLOC_* variables
    path = allocator.__file__
    out = subprocess.run([sys.executable, "-c", PROBE, path], capture_output=True, text=True, env=env, check=True)
    untuned, tuned, applied = map(int, out.stdout.split())
    assert untuned >= 16 << 20  # glibc's default: a block this large is its own mmap
    assert tuned == 0 and applied == len(SETTINGS)


@glibc
def test_a_variable_the_user_set_wins():
    applied = tune_malloc({"MALLOC_TOP_PAD_": "0"})
    assert set(applied) == set(SETTINGS) - {"MALLOC_TOP_PAD_"}
    assert tune_malloc({"PPT_TUNE_MALLOC": "0"}) == {}
