"""Real robot-free depth (../shared/real/): how often the detector fires, and how often a
detection survives verification against the robot's geometric model.

    python benchmarks/eval_real_negatives.py [--real ../shared/real] [--json OUT]

Every frame goes through what the server does to a frame: depth -> points (planar depth, the
recording's pinhole K) -> the upright frame from the recording's own gravity (TUM's
``cam2world`` with its fitted ``world_up``, HRT1's ``cam2base``, z up) -> the detector -> the
PoseFitter on its best three detections. None of these frames trained the shipped detector.
A frame counts as a raw false positive if a detection scores >= 0.5, as a verified false
positive if any detection is verified.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import inv_T, transform_points
from robocal.geometry.upright import T_world_upright
from robocal.model.detector import Detector
from robocal.model.refine import PoseFitter

SETS = {  # file: (key of camera-to-gravity-frame poses, that frame's up)
    "tum_fr1_xyz.npz": "cam2world",
    "tum_fr1_plant.npz": "cam2world",
    "hrt1_fetch_head_118.npz": "cam2base",
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", type=Path, default=Path(__file__).parents[1] / ".." / "shared"
                    / "real")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--checkpoint", type=Path)
    args = ap.parse_args()
    det = Detector.load(args.checkpoint)
    prof = det.profile
    fitter = PoseFitter.for_profile(prof)
    out: dict[str, dict] = {}
    for name, key in SETS.items():
        z = np.load(args.real / name)
        K = z["K"]
        depth = z["depth_mm"]
        h, w = depth.shape[1:]
        sensor = Sensor.from_intrinsics(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                                        depth_kind="planar", min_m=0.4, max_m=4.0)
        up = z["world_up"].astype(np.float64)
        raw = verified = 0
        top, ms = [], []
        for i in range(len(depth)):
            T_wc = z[key][i].astype(np.float64)
            pts = sensor.points(depth[i])
            T_wu = T_world_upright(T_wc, up)
            up_pts = transform_points(inv_T(T_wu) @ T_wc, pts).astype(np.float32)
            dets = det.detect(up_pts)
            t0 = time.perf_counter()
            fits = [fitter.fit(up_pts, d.T_upright_base) for d in dets[:3]]
            ms.append(1000 * (time.perf_counter() - t0))
            raw += bool(dets and dets[0].score >= 0.5)
            verified += any(f.verified for f in fits)
            top.append(dets[0].score if dets else 0.0)
        out[name] = {"frames": len(depth), "raw_fp_frames": raw, "verified_fp_frames": verified,
                     "max_score": float(max(top)), "fit_ms_median": float(np.median(ms))}
        print(f"{name}: {len(depth)} frames, raw FP {raw} ({100 * raw / len(depth):.1f} %), "
              f"verified FP {verified}, max score {max(top):.3f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
