"""robocal.allocator: glibc keeps freed memory once asked (checked in fresh processes, with
glibc's own counters: mallinfo2's blocks served by mmap, and the heap's size)."""

from __future__ import annotations

import ctypes
import os
import platform
import subprocess
import sys

import pytest

PROBE = """
import ctypes, sys
from robocal.allocator import keep_freed_memory
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                                               "usmblks", "fsmblks", "uordblks", "fordblks",
                                               "keepcost")]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = Info
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
def probe(n):
    before = libc.mallinfo2().hblks
    p = libc.malloc(n)
    grew = libc.mallinfo2().hblks > before
    libc.free(p)
    return grew
first = probe(8 << 20)  # over glibc's 128 kB default: served by mmap
if sys.argv[1] == "keep":
    assert keep_freed_memory() and keep_freed_memory()  # idempotent
second = probe(24 << 20)  # over the threshold 8 MB moved it to, under 32 MB
arena = libc.mallinfo2().arena  # after the free: kept (not trimmed) only when asked
print(first, second, arena >= 24 << 20)
"""

has_mallinfo2 = platform.libc_ver()[0] == "glibc" and hasattr(ctypes.CDLL(None), "mallinfo2")


@pytest.mark.skipif(not has_mallinfo2, reason="glibc 2.33 or later only (mallinfo2)")
def test_blocks_under_32_mb_come_from_the_heap_and_stay_once_asked() -> None:
    # The allocator's own environment settings would change what the probe sees.
    env = {k: v for k, v in os.environ.items()
           if k != "GLIBC_TUNABLES" and not k.startswith("MALLOC_")}

    def run(mode: str) -> list[str]:
        return subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True,
                              text=True, check=True, env=env).stdout.split()

    assert run("default") == ["True", "True", "False"]  # glibc alone: mmap'ed, returned
    assert run("keep") == ["True", "False", "True"]  # asked: from the heap, kept on free

