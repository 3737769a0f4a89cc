"""Where a detector's AP@0.5 goes: its top detections' errors, and its AP with one part of
every box that is near a robot replaced by the truth (an oracle).

    python benchmarks/ap_oracles.py --sets docs/eval/heldout-sets-fresh.json \
        --set "composited real backgrounds, 10 placements per held-out frame (seed 9905)" \
        --checkpoint model/weights/husky_iiwa.pt [--cache DIR] [--json OUT]

For each set it prints:

- how each robot's best-scored detection fares (robots with too few points, "hard", left
  out, as AP leaves them): a match (IoU >= 0.5 and heading within 90 degrees), facing
  backwards (IoU >= 0.1, heading more than 90 degrees off), misplaced (IoU 0.1-0.5, its
  heading within 90 degrees: its median yaw error is printed, since a box turned sideways
  loses its IoU), or none (no detection with IoU >= 0.1);
- AP@0.5 as evaluated, and with oracles: every detection near a robot (IoU >= 0.1 or its
  centre within 0.5 m) given the true yaw, the true centre in x and y, both, or only its
  flip undone (yaw + pi where it faced backwards), or a backwards one dropped (score 0).

An oracle's AP is what that part would be worth if the detector got it right and nothing
else changed; the gap between two of them says where the errors that cost AP lie. The
detector's results come from compare_ap's cache when there is one (``--cache``).
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
from pathlib import Path

import numpy as np

from robocal.geometry.boxes import box_iou_3d, yaw_error
from robocal.model.dataset import write_atomic
from robocal.model.evaluate import FrameResult

_spec = importlib.util.spec_from_file_location("compare_ap", Path(__file__).parent
                                               / "compare_ap.py")
compare_ap = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(compare_ap)

NEAR_IOU, NEAR_M = 0.1, 0.5  # a detection this close to a robot is "on" it, for the oracles
ORACLES = ("yaw", "xy", "yaw xy", "flip undone", "backwards dropped")


def ap50(results: list[FrameResult]) -> float:
    """AP@0.5 of the results as one ranking (as compute_metrics and compare_ap count it)."""
    return compare_ap.ap_of(compare_ap.matched(results), np.arange(len(results)))


def with_oracle(results: list[FrameResult], oracle: str) -> list[FrameResult]:
    """Copies of the results with ``oracle`` (one of ORACLES) applied to every detection on
    a robot (the first robot it is near, hard ones included: they are not counted anyway)."""
    out = []
    for r in results:
        boxes, scores = r.boxes.copy(), r.scores.copy()
        for i, b in enumerate(boxes):
            for gt in r.gt:
                if box_iou_3d(b, gt) < NEAR_IOU and np.linalg.norm(b[:2] - gt[:2]) > NEAR_M:
                    continue
                backwards = np.degrees(yaw_error(b[6], gt[6])) > 90
                if "yaw" in oracle:
                    boxes[i, 6] = gt[6]
                if "xy" in oracle:
                    boxes[i, :2] = gt[:2]
                if oracle == "flip undone" and backwards:
                    boxes[i, 6] = b[6] + np.pi
                if oracle == "backwards dropped" and backwards:
                    scores[i] = 0.0
                break
        o = copy.copy(r)
        o.boxes, o.scores = boxes, scores
        out.append(o)
    return out


def top_errors(results: list[FrameResult]) -> dict[str, float]:
    """Each countable robot's best-scored detection: shares matched, backwards, misplaced
    and missed, and the misplaced ones' median yaw error (degrees)."""
    kinds, yaw_misplaced = [], []
    for r in results:
        for g, gt in enumerate(r.gt):
            if r.gt_hard[g]:
                continue
            ious = [box_iou_3d(b, gt) for b in r.boxes]
            near = [i for i, v in enumerate(ious) if v >= NEAR_IOU]
            if not near:
                kinds.append("missed")
                continue
            i = near[0]  # boxes are best first
            ye = np.degrees(yaw_error(r.boxes[i, 6], gt[6]))
            if ye > 90:
                kinds.append("backwards")
            elif ious[i] < 0.5:
                kinds.append("misplaced")
                yaw_misplaced.append(ye)
            else:
                kinds.append("matched")
    n = max(len(kinds), 1)
    out = {k: kinds.count(k) / n for k in ("matched", "backwards", "misplaced", "missed")}
    out["robots"] = len(kinds)
    out["misplaced_yaw_median_deg"] = float(np.median(yaw_misplaced)) if yaw_misplaced \
        else float("nan")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=Path, required=True)
    ap.add_argument("--set", action="append", required=True, dest="set_names")
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--cache", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    sets = json.loads(args.sets.read_text())
    doc = {"checkpoint": str(args.checkpoint), "results": {}}
    for name in args.set_names:
        if not isinstance(sets.get(name), list):
            ap.error(f"--set {name!r}: not a list of datasets in {args.sets}")
        results = compare_ap.frame_results(args.checkpoint, sets[name], args.cache)
        errs = top_errors(results)
        aps = {"as evaluated": ap50(results),
               **{o: ap50(with_oracle(results, o)) for o in ORACLES}}
        doc["results"][name] = {"top_detection": errs, "ap50": aps}
        print(f"{name}: {errs['robots']} robots; best detection matched "
              f"{100 * errs['matched']:.1f} %, backwards {100 * errs['backwards']:.1f} %, "
              f"misplaced {100 * errs['misplaced']:.1f} % (yaw off a median "
              f"{errs['misplaced_yaw_median_deg']:.0f} deg), missed {100 * errs['missed']:.1f} %")
        print("  AP@0.5 " + ", ".join(f"{k} {v:.3f}" for k, v in aps.items()))
    if args.json:
        write_atomic(args.json, json.dumps(doc, indent=1).encode())


if __name__ == "__main__":
    main()
