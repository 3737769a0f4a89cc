"""How much of the detector's heading error the depth itself explains: each robot's rendered
points above the Husky's top plate (the arm and its base link), and the detector's metrics
split by whether there are any.

    python benchmarks/eval_observable.py DATASET [DATASET ...] [--checkpoint CKPT] [--json OUT]

The Husky alone is nearly symmetric front to back (its surface model tops out at 0.39 m,
and its parts above 0.3 m span x -0.38 to +0.38 m about the base): with nothing above its
plate in view, the depth says little of which way it faces, and a detector that gives one
heading per robot can only guess it there (about half backwards). Robots count as "heading
observable" with at least ``--min-points`` of their rendered pixels (the renderer's
``robot_mask``, as the frame shows them, within the sensor's range) more than 0.42 m above
the floor in the base frame: a heuristic cut, not a proof. Frames with exactly one robot, as
every held-out set here has.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from robocal.geometry.boxes import T_from_box
from robocal.geometry.transforms import inv_T, transform_points
from robocal.model.dataset import Dataset, DepthFrame, Label, Sample
from robocal.model.detector import Detector
from robocal.model.evaluate import compute_metrics, json_safe, scored_dataset

PLATE_M = 0.42  # above the Husky's highest point (0.391 m): only the arm stands there


def above_plate(ds: Dataset, frame: DepthFrame, label: Label, sample: Sample,
                center_base: np.ndarray) -> int:
    """The robot's rendered pixels more than PLATE_M above the floor, in its base frame."""
    if frame.robot_mask is None:
        raise ValueError(f"{ds.root}: frame {frame.id} has no robot_mask (not rendered?)")
    # The robot's pixels alone, through the sensor and into the upright frame as the detector
    # gets them (its range limits).
    depth = np.where(frame.robot_mask, frame.depth, 0).astype(frame.depth.dtype)
    p_upright = ds.sample(frame.id, frame=replace(frame, depth=depth), label=label).points
    p_base = transform_points(inv_T(T_from_box(sample.boxes[0], center_base)), p_upright)
    return int((p_base[:, 2] > PLATE_M).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", type=Path)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--min-points", type=int, default=30)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    det = Detector.load(args.checkpoint)
    cb = det.profile.box_center_base
    groups: dict[str, list] = {"heading observable": [], "base only": []}
    counts: list[int] = []
    for root in args.data:
        ds = Dataset(root)
        usable = [f for f in ds.ids if (lab := ds.label(f)) is not None and lab.usable]
        for fid, (label, sample, _, res) in zip(usable, scored_dataset(det, ds, 100, None),
                                                strict=True):
            if len(sample.boxes) != 1:
                continue
            n = above_plate(ds, ds.frame(fid), label, sample, cb)
            counts.append(n)
            groups["heading observable" if n >= args.min_points else "base only"].append(res)
    out = {"data": [str(d) for d in args.data], "checkpoint": str(args.checkpoint or "shipped"),
           "min_points": args.min_points, "above_plate": counts, "groups": {}}
    for name, results in groups.items():
        m = compute_metrics(results, cb)
        out["groups"][name] = {"robots": len(results), "ap50": json_safe(m.ap50),
                               "ap25": json_safe(m.ap25), "flip_rate": json_safe(m.flip_rate),
                               "yaw_err_median_deg": json_safe(m.yaw_err_median_deg)}
        print(f"{name}: {len(results)} robots, AP@0.5 {m.ap50:.3f}, flips "
              f"{100 * m.flip_rate:.1f} %, yaw median {m.yaw_err_median_deg:.1f} deg")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
