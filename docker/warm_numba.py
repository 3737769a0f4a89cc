"""Build-time warm-up of the server image: compile numba's kernels into NUMBA_CACHE_DIR.

    NUMBA_CACHE_DIR=/opt/robocal/numba-cache python docker/warm_numba.py

Runs the server's own warm-up (robocal.server.warmup.warm_up: the shipped detector on single
clouds and on a batch, then every codec once), which compiles every numba kernel the server
calls (the point ops of model/pointops.py, single and batched; rvl in robocal/wire/codecs.py)
with the signatures the server calls them with. numba writes each into the cache folder, so a
container loads them in milliseconds instead of compiling for tens of seconds at start-up.

Exit 1 if the cache ends up without the point ops' or the codecs' entries (a renamed or
uncached kernel would otherwise make every container compile again, silently).

numba keys a cache entry on the source file (path, mtime, size) and on the CPU model and
features: the entries fit containers of this image on the kind of CPU it was built on. On
another CPU numba compiles once, in the server's warm-up (before /readyz says ready), and
writes the result beside them, which is why the folder belongs to the service user.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

# The modules whose kernels the server uses; each must have entries in the cache.
KERNEL_MODULES = ("pointops", "codecs")


def cached(cache_dir: Path) -> dict[str, int]:
    """Number of cached functions (.nbi index files) per module of KERNEL_MODULES."""
    return {m: len(list(cache_dir.rglob(f"{m}.*.nbi"))) for m in KERNEL_MODULES}


def main() -> int:
    cache = os.environ.get("NUMBA_CACHE_DIR")
    if not cache:
        print("NUMBA_CACHE_DIR is not set: numba would cache beside the installed package",
              file=sys.stderr)
        return 1
    from robocal.model.detector import Detector
    from robocal.server.warmup import warm_up

    t0 = time.perf_counter()
    # The CPU: no GPU at build time; the CUDA image's codecs and CPU paths are the same code.
    # A batch of 2 compiles the batched (parallel) kernels too, whatever max_batch serves.
    warm_up(Detector.load(None, device="cpu"), max_batch=2)
    counts = cached(Path(cache))
    print(f"numba cache {cache}: {counts} functions, {time.perf_counter() - t0:.1f} s")
    missing = [m for m, n in counts.items() if n == 0]
    if missing:
        print(f"no cached kernels of {missing} in {cache}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
