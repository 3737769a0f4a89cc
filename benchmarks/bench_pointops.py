"""Benchmark the PointNet++ point ops: numba CPU kernels vs the pure-torch (CUDA) path on CPU.

Usage: python benchmarks/bench_pointops.py [--points 40000] [--repeats 10] [--cold]
                                           [--naive-repeats 3] [--torch-threads T]

Times one synthetic indoor scene (floor, three walls, a table; 5 mm noise) of --points points
with VoteNet's first-layer sizes: FPS to 2048 seeds, ball query radius 0.2 / 64 samples around
them, and 3-NN interpolation of 128 features from the seeds back onto all points.
"""

# ruff: noqa: E402
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

# See model/__init__.py: passive OpenMP waiting, set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch

ROOT = Path(__file__).resolve().parents[1]
NPOINT, RADIUS, NSAMPLE, CHANNELS = 2048, 0.2, 64, 128


def room_cloud(n: int, seed: int = 0) -> torch.Tensor:
    """(1, n, 3) float32 points on the floor and walls of a 6 x 5 x 3 m room and a table top."""
    gen = torch.Generator().manual_seed(seed)
    face = torch.randint(0, 5, (n,), generator=gen)
    u, v = torch.rand(2, n, generator=gen, dtype=torch.float64)
    zero = torch.zeros(n, dtype=torch.float64)
    faces = [
        (u * 6, v * 5, zero),  # floor
        (u * 6, zero, v * 3),  # wall y = 0
        (zero, v * 5, u * 3),  # wall x = 0
        (u * 6, zero + 5, v * 3),  # wall y = 5
        (2 + u, 2 + v, zero + 0.8),  # table top
    ]
    pts = torch.zeros(n, 3, dtype=torch.float64)
    for i, coords in enumerate(faces):
        mask = face == i
        pts[mask] = torch.stack([c[mask] for c in coords], dim=-1)
    pts += 0.005 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return pts.float()[None]


def time_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, min) wall time in ms over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), 1e3 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=40000, help="points in the cloud")
    parser.add_argument("--repeats", type=int, default=10, help="timed runs of the fast path")
    parser.add_argument(
        "--naive-repeats", type=int, default=3, help="timed runs of the (slow) pure-torch path"
    )
    parser.add_argument("--torch-threads", type=int, help="torch.set_num_threads before timing")
    parser.add_argument(
        "--cold", action="store_true", help="empty numba cache, so first calls time a full compile"
    )
    args = parser.parse_args()
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    if args.cold:
        os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="numba-cold-")

    # Imported here: numba reads NUMBA_CACHE_DIR when it is first imported.
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    import numba

    from robocal.model import pointops as po

    xyz = room_cloud(args.points)
    feats = torch.randn(1, CHANNELS, NPOINT, generator=torch.Generator().manual_seed(1))

    # First calls compile the kernels (or load them from numba's cache) on a tiny input.
    tiny = xyz[:, :256]
    first = {}
    for name, call in [
        ("furthest_point_sample", lambda: po.furthest_point_sample(tiny, 16)),
        ("ball_query", lambda: po.ball_query(tiny, tiny[:, :16], RADIUS, 8)),
        ("three_nn", lambda: po.three_nn(tiny, tiny[:, :16])),
    ]:
        start = time.perf_counter()
        call()
        first[name] = 1e3 * (time.perf_counter() - start)
    kernels = [po._fps_one, po._ball_query_kernel, po._three_nn_kernel]
    misses = sum(sum(k.stats.cache_misses.values()) for k in kernels)
    hits = sum(sum(k.stats.cache_hits.values()) for k in kernels)

    idx = po.furthest_point_sample(xyz, NPOINT)
    seeds = po.gather_points(xyz.transpose(1, 2).contiguous(), idx).transpose(1, 2).contiguous()
    group_idx = po.ball_query(xyz, seeds, RADIUS, NSAMPLE)
    dist2, nn_idx = po.three_nn(xyz, seeds)
    recip = 1.0 / (dist2.sqrt() + 1e-8)
    weight = recip / recip.sum(-1, keepdim=True)
    point_feats = torch.randn(1, CHANNELS, args.points)

    def naive_interpolate() -> torch.Tensor:
        d2, i = po.three_nn_naive(xyz, seeds)
        r = 1.0 / (d2.sqrt() + 1e-8)
        return po.three_interpolate(feats, i, r / r.sum(-1, keepdim=True))

    n = args.points
    rows: list[tuple[str, str, Callable[[], object], Callable[[], object] | None]] = [
        (
            "furthest_point_sample",
            f"{n} -> {NPOINT}",
            lambda: po.furthest_point_sample(xyz, NPOINT),
            lambda: po.furthest_point_sample_naive(xyz, NPOINT),
        ),
        (
            "ball_query",
            f"{NPOINT} x {NSAMPLE} in {n}, r={RADIUS}",
            lambda: po.ball_query(xyz, seeds, RADIUS, NSAMPLE),
            lambda: po.ball_query_naive(xyz, seeds, RADIUS, NSAMPLE),
        ),
        (
            "three_nn",
            f"{n} among {NPOINT}",
            lambda: po.three_nn(xyz, seeds),
            lambda: po.three_nn_naive(xyz, seeds),
        ),
        (
            "interpolate_features",
            f"C={CHANNELS}, {NPOINT} -> {n}",
            lambda: po.interpolate_features(xyz, seeds, feats),
            naive_interpolate,
        ),
        (
            "group_points",
            f"C={CHANNELS}, {NPOINT} x {NSAMPLE} of {n}",
            lambda: po.group_points(point_feats, group_idx),
            None,
        ),
        (
            "three_interpolate",
            f"C={CHANNELS}, {NPOINT} -> {n}",
            lambda: po.three_interpolate(feats, nn_idx, weight),
            None,
        ),
    ]

    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}")
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"cpu count: {os.cpu_count()}, load average: {load}, python {platform.python_version()}")
    print(
        f"torch {torch.__version__} threads={torch.get_num_threads()}; numba {numba.__version__} "
        f"threads={po.numba_threads()} layer={numba.threading_layer()}; "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}"
    )
    print(
        f"cloud: synthetic room, {n} points; fast repeats={args.repeats}, "
        f"naive repeats={args.naive_repeats}"
    )
    state = "compiled" if misses else "loaded from numba cache" if hits else "already in memory"
    print(f"first calls ({state}): " + ", ".join(f"{k} {v:.0f} ms" for k, v in first.items()))
    print()
    header = (
        f"{'op':<22} {'size':<32} {'fast median':>11} {'(min)':>7} {'naive median':>12} "
        f"{'(min)':>7} {'speedup':>7}"
    )
    print(header + "\n" + "-" * len(header) + "  (ms)")
    for name, size, fast, naive in rows:
        fast()  # warm caches and the allocator
        fast_med, fast_min = time_ms(fast, args.repeats)
        line = f"{name:<22} {size:<32} {fast_med:>11.2f} {fast_min:>7.2f}"
        if naive is None:
            print(f"{line} {'(same op)':>12}")
            continue
        naive_med, naive_min = time_ms(naive, args.naive_repeats)
        print(f"{line} {naive_med:>12.1f} {naive_min:>7.1f} {naive_med / fast_med:>6.0f}x")
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"load average after: {load}")


if __name__ == "__main__":
    main()
