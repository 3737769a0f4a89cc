"""glibc's allocator, tuned for a process that runs the detector frame after frame.

By default glibc serves blocks over its (dynamic) mmap threshold with fresh ``mmap`` calls and
returns them with ``munmap``, and trims the heap's top back to the system when more than
128 kB is free there. The detector allocates and frees the same few megabytes of tensors
every frame (a 12k-point cloud's features are 1.5 to 6 MB each), so each frame faults its
pages in again. Keeping freed memory in the process (``keep_freed_memory``) made a full
long-throw frame 8 to 13 % faster at p50 on this project's machine in a quiet window (a
noisy one later showed no ranking either way: docs/benchmarks.md), at the cost of RSS
staying at its high-water mark. The training recipes' ``GLIBC_TUNABLES`` set similar
thresholds (and huge pages) from the environment, before the process starts.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import platform

log = logging.getLogger("robocal")

# <malloc.h>
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20  # tensors below this come from the heap
TRIM_THRESHOLD_BYTES = 2**31 - 1  # the largest an int takes: the heap is never trimmed


def keep_freed_memory() -> bool:
    """Ask glibc to keep freed memory for reuse (mmap threshold 32 MB, no trimming).

    Process-wide and idempotent; True where glibc took both settings, False where the C
    library is not glibc (musl, macOS, Windows: left as it is) or refused one. An allocator
    preloaded in glibc's place (jemalloc, tcmalloc) ignores them although glibc says yes.
    """
    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c")).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    refused = [name for name, param, value in
               (("mmap threshold", M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES),
                ("trim threshold", M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
               if mallopt(param, value) != 1]
    if refused:
        log.warning("glibc's mallopt refused the %s", " and the ".join(refused))
    return not refused
