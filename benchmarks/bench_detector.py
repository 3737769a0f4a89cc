"""Detector latency on a full HoloLens 2 long-throw frame (320 x 288, every pixel valid).

    python benchmarks/bench_detector.py                      # random-init `cpu` model
    python benchmarks/bench_detector.py --config paper
    python benchmarks/bench_detector.py --checkpoint model/weights/husky_iiwa.pt
    python benchmarks/bench_detector.py --checkpoint A.pt --checkpoint B.pt   # interleaved
    python benchmarks/bench_detector.py --checkpoint A.pt --data DATASET      # real scenes
    python benchmarks/bench_detector.py --checkpoint A.pt --unfolded          # BN kept too

The timing covers what a server does per frame: depth -> camera points (LUT), the upright
transform, then Detector.detect (subsampling, the network, decoding, NMS). Weights do not
change the network's cost, only NMS's (how many proposals pass the threshold): a random model
is run with a zero threshold, the worst case for NMS (``--worst-case`` runs a checkpoint so:
with a second stage, it then judges its full ``roi_proposals`` boxes every frame). As the
server, it first asks glibc to keep freed memory (robocal/allocator.py; ``--default-malloc``
leaves glibc's defaults, to compare).

The block frame is not a scene: on it the first stage keeps one to four boxes, where a room
with a robot in it keeps five to eight for the second stage to judge. ``--data DATASET``
times the frames of a rendered or recorded dataset instead (its first ``--frames``, each
once per run, in its own sensor) and reports how many boxes the second stage judged.
``--unfolded`` also runs each checkpoint's network with its BatchNorms as trained
(model/detector.py ``fold_batchnorm``), interleaved, to measure what folding them saves.
"""

# ruff: noqa: E402
from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

# See model/votenet.py: passive OpenMP waiting, before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robocal.allocator import keep_freed_memory
from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import inv_T, make_T, rot_x, transform_points
from robocal.geometry.upright import T_world_upright
from robocal.model.checkpoint import load_checkpoint
from robocal.model.dataset import Dataset
from robocal.model.detector import Detector
from robocal.model.pointops import numba_threads
from robocal.model.profiles import load_profile
from robocal.model.votenet import VoteNet, get_config

WORLD_UP = (0.0, 1.0, 0.0)  # HoloLens


def synthetic_frame(sensor: Sensor) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H,W) uint16 mm: 2 m everywhere, a box-shaped block at 1.5 m; and T_world_camera
    of a headset 1.6 m up, looking 25 degrees down."""
    depth = np.full((sensor.height, sensor.width), 2000, np.uint16)
    depth[130:230, 100:220] = 1500
    # Camera axes in a y-up world: x right, y down, z forward, then pitched down.
    R_wc = np.diag([1.0, -1.0, -1.0]) @ rot_x(np.radians(-25))
    return depth, make_T(R_wc, [0.0, 1.6, 0.0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", default=[],
                    help="a trained checkpoint (default: random); repeat it to compare "
                         "several, run by run interleaved (the machine's noise hits all alike)")
    ap.add_argument("--config", default="cpu", choices=["cpu", "paper"])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--worst-case", action="store_true",
                    help="checkpoints run with a zero score threshold: NMS over every "
                         "proposal, and a second stage (if any) on its full roi_proposals")
    ap.add_argument("--default-malloc", action="store_true",
                    help="leave glibc's allocator defaults (the server keeps freed memory)")
    ap.add_argument("--data", type=Path, default=None,
                    help="time this dataset's frames (robot and room) instead of the block")
    ap.add_argument("--frames", type=int, default=40, help="with --data: its first N frames")
    ap.add_argument("--unfolded", action="store_true",
                    help="also run each checkpoint with its BatchNorms unfolded, interleaved")
    args = ap.parse_args()
    kept = False if args.default_malloc else keep_freed_memory()

    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    dets: list[tuple[str, Detector]] = []
    for ck in args.checkpoint:
        det = Detector.load(ck, device=args.device)
        if args.worst_case:
            det.model.cfg = replace(det.cfg, score_threshold=0.0)
        dets.append((ck, det))
        if args.unfolded:
            raw = copy.copy(det)  # the same detector, its network as trained (BN unfolded)
            raw.model, _ = load_checkpoint(ck, det.device)
            raw.model.cfg = det.cfg
            dets.append((f"{ck} (BatchNorm unfolded)", raw))
    if not dets:
        torch.manual_seed(0)
        cfg = replace(get_config(args.config), score_threshold=0.0)
        dets.append(("(random init)", Detector(VoteNet(cfg), load_profile("husky_iiwa"),
                                               device=args.device)))
    if args.data is None:
        sensor = Sensor.from_preset("hl2_longthrow")
        depth, T_wc = synthetic_frame(sensor)
        frames = [(sensor, depth, T_wc, WORLD_UP)]
        where = f"frame {sensor.width}x{sensor.height}"
    else:
        ds = Dataset(args.data)
        frames = [(ds.sensor, f.depth, f.T_world_camera, ds.world_up)
                  for f in map(ds.frame, ds.ids[: args.frames])]
        sensor = ds.sensor
        where = f"{len(frames)} frames of {args.data} ({sensor.width}x{sensor.height})"

    def upright_points(frame) -> np.ndarray:
        """Depth -> (N,3) points in the upright frame: p_upright = T_upright_camera p_camera."""
        sens, depth, T_world_camera, up = frame
        T_upright_camera = inv_T(T_world_upright(T_world_camera, up)) @ T_world_camera
        return transform_points(T_upright_camera, sens.points(depth))

    def run_once(det: Detector, frame) -> tuple[float, float]:
        t0 = time.perf_counter()
        pts_u = upright_points(frame)
        t1 = time.perf_counter()
        det.detect(pts_u)
        if det.device.type == "cuda":
            torch.cuda.synchronize()
        t2 = time.perf_counter()
        return t1 - t0, t2 - t0

    def judged(det: Detector, pts_u: np.ndarray) -> int:
        """How many boxes the second stage judges on this cloud (0 without one)."""
        pts = pts_u[np.isfinite(pts_u).all(axis=1)].astype(np.float32)
        first, _ = det.first_stage([pts])[0]
        return min(len(first), det.cfg.roi_proposals) if det.cfg.roi else 0

    for _ in range(args.warmup):  # numba JIT / cache load, allocator warm-up
        for _, det in dets:
            run_once(det, frames[0])
    pre: dict[str, list[float]] = {name: [] for name, _ in dets}
    total: dict[str, list[float]] = {name: [] for name, _ in dets}
    shape: dict[str, tuple[float, float]] = {}
    for _ in range(args.runs):
        for frame in frames:
            for name, det in dets:
                a, b = run_once(det, frame)
                pre[name].append(a)
                total[name].append(b)
    clouds = [upright_points(f) for f in frames]  # outside the timing: what each frame holds
    for name, det in dets:
        shape[name] = (float(np.median([len(c) for c in clouds])),
                       float(np.mean([judged(det, c) for c in clouds])))
    print(f"torch threads {torch.get_num_threads()}  numba threads {numba_threads()}  "
          f"OMP_WAIT_POLICY {os.environ.get('OMP_WAIT_POLICY')}  load {os.getloadavg()[0]:.2f}"
          f"{'  worst case (score threshold 0)' if args.worst_case else ''}"
          f"  malloc {'keeps freed memory' if kept else 'glibc defaults'}")
    for name, det in dets:
        cfg = det.cfg
        n_pts, n_judged = shape[name]
        ms = np.array(total[name]) * 1000
        second = (f", the second stage judging {n_judged:.1f} boxes (of at most "
                  f"{cfg.roi_proposals}) a frame" if cfg.roi else "")
        print(f"config {cfg.name}  checkpoint {name}  device {det.device}")
        print(f"  {where}: {n_pts:.0f} points (median) -> {cfg.infer_points or n_pts:.0f} "
              f"network points, {cfg.num_proposals} proposals{second}")
        print(f"  preprocess (depth -> upright points) p50 {np.median(pre[name]) * 1000:.1f} ms")
        print(f"  total over {len(ms)} frames timed: p50 {np.percentile(ms, 50):.1f} ms  "
              f"p90 {np.percentile(ms, 90):.1f} ms  min {ms.min():.1f} ms")


if __name__ == "__main__":
    main()
