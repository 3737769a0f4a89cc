"""Does the robot's model tell front from back better than the detector? The refiner's own
choice between each detection's heading and its turn-round, applied to the detector's boxes.

    python benchmarks/eval_model_heading.py DATASET [DATASET ...] [--checkpoint CKPT]
        [--top 8] [--min-score 0.01] [--json OUT]

The datasets are pooled (one AP). For each frame the detector runs; each of its best ``--top``
detections scoring ``--min-score`` or more is fitted by ``PoseFitter.fit`` (model/refine.py:
the rigid model's visible surface, z-buffered, registered from the detection's heading and,
unless that explains the surface and something stands above the arm's mount, from its
turn-round too, the better explained kept, the arm's mount breaking near-ties), joints not
sent, with the profile's box, as the held-out evaluations run it. The detector's box is then
kept as it is, or turned round where the fit chose the turn-round (``fit.flipped``): nothing
else of the fit is used, so the difference is the model's heading decision alone, before
any refinement. AP@0.5 and heading flips (the best detection more than 90 degrees off) for
both, and the fit's time.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from robocal.geometry.transforms import wrap_angle
from robocal.model.dataset import write_atomic
from robocal.model.detector import Detection, Detector
from robocal.model.evaluate import FrameResult, compute_metrics, json_safe, scored_frames
from robocal.model.refine import FitConfig, PoseFitter


def with_model_heading(fitter: PoseFitter, points: np.ndarray, dets: list[Detection],
                       res: FrameResult, top: int, min_score: float
                       ) -> tuple[FrameResult, list[float], int]:
    """One frame's detector result with each of its best ``top`` detections (score >=
    ``min_score``) turned round where the refiner's fit on ``points`` (N,3, upright) chose
    the turn-round -> that result, the fits' times (ms) and how many were turned round."""
    boxes = res.boxes.copy()
    fit_ms, flipped = [], 0
    for i, d in enumerate(dets[:top]):
        if d.score < min_score:
            break
        t0 = time.perf_counter()
        fit = fitter.fit(points, d.T_upright_base, None)
        fit_ms.append(1000 * (time.perf_counter() - t0))
        if fit.flipped:
            boxes[i, 6] = wrap_angle(boxes[i, 6] + np.pi)
            flipped += 1
    return (FrameResult(boxes=boxes, scores=res.scores, gt=res.gt, gt_hard=res.gt_hard),
            fit_ms, flipped)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", type=Path)
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--min-score", type=float, default=0.01)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    det = Detector.load(args.checkpoint, device="cpu")
    fitter = PoseFitter.for_profile(det.profile, FitConfig(starts=2))
    plain, turned, fit_ms, flipped = [], [], [], 0
    for _, sample, dets, res in scored_frames(det, args.data, 100, None):
        frame, ms, n = with_model_heading(fitter, sample.points, dets, res, args.top,
                                          args.min_score)
        plain.append(res)
        turned.append(frame)
        fit_ms += ms
        flipped += n
    out = {"checkpoint": str(args.checkpoint or "shipped"), "data": [str(d) for d in args.data],
           "fits": len(fit_ms), "turned_round": flipped,
           "fit_ms_median": float(np.median(fit_ms)) if fit_ms else None}
    for name, rs in (("detector", plain), ("detector, model's heading", turned)):
        m = compute_metrics(rs, det.profile.box_center_base)
        out[name] = {"ap50": m.ap50, "flips": m.flip_rate, "yaw_deg": m.yaw_err_median_deg}
        print(f"{name}: AP@0.5 {m.ap50:.3f}, flips {100 * m.flip_rate:.1f} %, "
              f"yaw {m.yaw_err_median_deg:.2f} deg")
    print(f"{flipped} of {len(fit_ms)} detections turned round; fit "
          f"{out['fit_ms_median'] or 0:.1f} ms median")
    if args.json:
        write_atomic(args.json, json.dumps(json_safe(out), indent=1).encode())


if __name__ == "__main__":
    main()
