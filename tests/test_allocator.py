"""robocal.allocator: glibc keeps freed memory once asked (checked in fresh processes, with
glibc's own counters: mallinfo2's count of blocks served by mmap)."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from robocal.allocator import keep_freed_memory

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
libc.free.argtypes = [ctypes.c_void_p]
def mmapped(n):
    before = libc.mallinfo2().hblks
    p = libc.malloc(n)
    grew = libc.mallinfo2().hblks > before
    libc.free(p)
    return grew
first = mmapped(8 << 20)  # over glibc's 128 kB default: served by mmap
if sys.argv[1] == "keep":
    assert keep_freed_memory()
print(first, mmapped(24 << 20))  # over the threshold 8 MB moved it to, under 32 MB
"""

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")


@glibc
def test_blocks_under_32_mb_come_from_the_heap_once_asked() -> None:
    def run(mode: str) -> str:
        return subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True,
                              text=True, check=True).stdout.split()

    assert run("default") == ["True", "True"]  # glibc alone: mmap'ed, and again
    assert run("keep") == ["True", "False"]  # asked: from the heap, kept on free


@glibc
def test_it_is_idempotent() -> None:
    assert keep_freed_memory() and keep_freed_memory()
