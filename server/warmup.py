"""Warm-up: what the model and the codecs run once before the server says it is ready.

JIT-compiled point ops, torch's first calls and codecs with JIT-compiled kernels cost seconds
on first use; paid here, they never land on a client's first frame.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from robocal.wire.codecs import CODECS, decode_array, encode_array

log = logging.getLogger("robocal.server")


def warmup_cloud(n: int, seed: int = 0) -> np.ndarray:
    """An upright scene (floor, a wall, a robot-sized box) of ``n`` points, (n,3) float32."""
    rng = np.random.default_rng(seed)
    k = n // 3
    floor = np.column_stack([rng.uniform(-2, 2, k), rng.uniform(0.5, 4, k),
                             np.full(k, -1.6)])
    wall = np.column_stack([rng.uniform(-2, 2, k), np.full(k, 4.0), rng.uniform(-1.6, 1, k)])
    box = np.column_stack([rng.uniform(-0.5, 0.8, n - 2 * k), rng.uniform(1.8, 2.5, n - 2 * k),
                           rng.uniform(-1.6, -0.4, n - 2 * k)])
    return np.concatenate([floor, wall, box]).astype(np.float32)


def warm_up(det: Any, max_batch: int) -> None:
    """Run a detector (model.detector.Detector) on single clouds and on one batch of
    ``max_batch``, then every codec once."""
    t0 = time.perf_counter()
    n = det.cfg.infer_points or 20000
    clouds = [warmup_cloud(n, seed) for seed in range(max(1, max_batch))]
    det.detect(clouds[0])
    if len(clouds) > 1:
        det.detect(clouds)
    det.detect(clouds[0])
    if getattr(det.model, "roi", None) is not None:
        # The second stage (its numba crop kernel) runs only where the first stage finds
        # something, which a warm-up cloud need not give: run it on a box of its own.
        from robocal.model.detector import Detection

        box = np.array([0.15, 2.15, -1.0, 1.31, 0.7, 1.24, 0.0])
        det.second_stage(clouds[0], -1.6, [Detection(score=1.0, box=box,
                                                     T_upright_base=np.eye(4))])
    # rvl loads or compiles its kernels on first use: a second or so.
    depth = np.full((8, 8), 1000, np.uint16)
    for codec in CODECS:
        enc = encode_array(depth, codec)
        decode_array("uint16", [8, 8], codec, enc["data"], 1 << 20)
    log.info("model warm in %.1f s", time.perf_counter() - t0)
