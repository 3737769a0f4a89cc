"""Verification's occluder rule against the rule before it, on the same detections.

    python benchmarks/ab_verify.py DATASET [DATASET ...] [--checkpoint CKPT] [--joints]
                                   [--limit N] [--json OUT]

The detector runs once per frame; its best three detections are refined and verified twice,
with ``FitConfig(occluders_hide=False)`` (every nearer return counts against coverage, the
fit uses the model's self-visible surface) and with the default (model/refine.py,
docs/verification.md). Reported for each: verified AP@0.5 and top-1 recall, position and yaw
errors and heading flips of the verified detections, robot-free frames with a verified
detection, and the fits' CPU time per frame (process time: it holds on a shared machine).
Several datasets are pooled, as ``robocal eval`` pools them.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from robocal.model.detector import Detector
from robocal.model.evaluate import (
    FrameResult,
    compute_metrics,
    json_safe,
    scored_frames,
    verified_result,
)
from robocal.model.refine import FitConfig, PoseFitter
from robocal.model.robot_model import load_robot_model

RULES = {"before": FitConfig(occluders_hide=False), "occluders hide": FitConfig()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", type=Path)
    ap.add_argument("--checkpoint", type=Path, default=None, help="default: shipped weights")
    ap.add_argument("--joints", action="store_true", help="give the fit the rendered joints")
    ap.add_argument("--limit", type=int, default=None, help="frames per dataset at most")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    det = Detector.load(args.checkpoint)
    prof = det.profile
    model = load_robot_model(prof)
    fitters = {name: PoseFitter(model, cfg, box_min=prof.box_min, box_max=prof.box_max)
               for name, cfg in RULES.items()}
    verified: dict[str, list[FrameResult]] = {name: [] for name in RULES}
    cpu_ms: dict[str, list[float]] = {name: [] for name in RULES}
    fp = dict.fromkeys(RULES, 0)
    raw = []
    for label, sample, dets, res in scored_frames(det, args.data, 100, args.limit):
        raw.append(res)
        joints = label.extra.get("joints") if args.joints else None
        for name, fitter in fitters.items():
            t0 = time.process_time()
            kept = verified_result(fitter, prof.box_center_base, sample, dets, res, joints, 3)
            cpu_ms[name].append(1000 * (time.process_time() - t0))
            fp[name] += bool(len(sample.boxes) == 0 and len(kept.boxes))
            verified[name].append(kept)
    cb = prof.box_center_base
    m = compute_metrics(raw, cb)
    out: dict = {"data": [str(d) for d in args.data], "joints": args.joints,
                 "frames": m.frames, "robot_free_frames": m.empty_frames,
                 "detector_ap50": json_safe(m.ap50), "rules": {}}
    for name in RULES:
        v = compute_metrics(verified[name], cb)
        out["rules"][name] = json_safe({
            "verified_ap50": v.ap50, "verified_top1_recall": v.top1_recall,
            "pos_err_median_m": v.pos_err_median_m, "yaw_err_median_deg": v.yaw_err_median_deg,
            "flip_rate": v.flip_rate, "verified_fp_frames": fp[name],
            "fit_cpu_ms_median": float(np.median(cpu_ms[name])) if cpu_ms[name] else None})
        r = out["rules"][name]
        print(f"{name}: verified AP@0.5 {v.ap50:.3f}, flips {100 * v.flip_rate:.1f} %, "
              f"verified FP {fp[name]} of {m.empty_frames}, fit CPU median "
              f"{r['fit_cpu_ms_median']:.1f} ms")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
