"""How much of each robot's box the image holds, and the detector's metrics split by it.

    python benchmarks/eval_in_view.py DATASET [DATASET ...] [--checkpoint CKPT]
        [--only-near M] [--json OUT]

A robot's "box in view" is how many of its label box's 8 corners and centre project into
the image (onto a pixel of the sensor's LUT), "top in view" how many of its 4 top corners do
(husky_iiwa's box is 1.24 m tall: with none, the arm's upper part and the box's top are out of
the picture). The composites of real recordings (robocal composite) differ most from the
synthetic sets here: docs/real-data.md, "What the composites show".

``--only-near M`` runs the detector on the points within M metres (horizontally) of the true
box's centre only: the rest of the room taken away, to tell whether clutter elsewhere in the
frame is what the detector fails on. Frames with exactly one robot, as every held-out set here
has.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from robocal.geometry.boxes import T_from_box, box_corners
from robocal.geometry.transforms import inv_T, transform_points
from robocal.model.dataset import Dataset, DepthFrame, Label, Sample
from robocal.model.detector import Detector
from robocal.model.evaluate import FrameResult, compute_metrics, frame_result, json_safe

# By how many of the box's 9 points (8 corners, centre) lie in the image.
GROUPS = ((0, 3, "0-3 of 9"), (4, 6, "4-6 of 9"), (7, 8, "7-8 of 9"), (9, 9, "9 of 9"))
# By how many of the box's 24 cells show the robot (robot_cells).
CELL_GROUPS = ((0, 2, "0-2 of 24 (a fragment)"), (3, 5, "3-5 of 24"), (6, 9, "6-9 of 24"),
               (10, 24, "10 or more of 24"))


class ImageTest:
    """Whether camera-frame points project onto the sensor's image: the nearest LUT entry of
    their unit-plane coordinates lies within 1.5 pixels (works for any lens, fisheye too)."""

    def __init__(self, lut: np.ndarray) -> None:
        uv = lut.reshape(-1, 2)
        uv = uv[np.isfinite(uv).all(1)]
        self.tree = cKDTree(uv)
        h, w = lut.shape[:2]
        c = lut[h // 2, w // 2 - 1: w // 2 + 1, 0]
        self.tol = 1.5 * abs(float(c[1] - c[0]))

    def __call__(self, P_camera: np.ndarray) -> np.ndarray:
        z = P_camera[:, 2]
        uv = P_camera[:, :2] / np.maximum(z, 1e-9)[:, None]
        d, _ = self.tree.query(uv)
        return (z > 0.05) & (d <= self.tol)


def box_in_view(frame: DepthFrame, sample: Sample, inside: ImageTest) -> tuple[int, int]:
    """(how many of the box's 8 corners and centre are in the image, of its 4 top corners)."""
    g = sample.boxes[0]
    P = np.vstack([box_corners(g), g[None, :3]])
    ins = inside(transform_points(inv_T(frame.T_world_camera) @ sample.T_world_upright, P))
    top = P[:8, 2] > g[2]
    return int(ins.sum()), int(ins[:8][top].sum())


def robot_cells(ds: Dataset, frame: DepthFrame, label: Label, sample: Sample,
                grid=(4, 2, 3), min_points: int = 3) -> int:
    """How many cells of the label box cut into a ``grid`` (length, width, height) hold at
    least ``min_points`` of the robot's own pixels (the renderer's ``robot_mask``, through the
    sensor and its range limits): how much of the robot the frame shows, whatever the image's
    edges and nearer surfaces took (a whole husky_iiwa seen from one side fills 10-20 of the
    24; a wheel seen up close, 1-2)."""
    if frame.robot_mask is None:
        raise ValueError(f"{ds.root}: frame {frame.id} has no robot_mask (not rendered?)")
    depth = np.where(frame.robot_mask, frame.depth, 0).astype(frame.depth.dtype)
    p_upright = ds.sample(frame.id, frame=replace(frame, depth=depth), label=label).points
    g = sample.boxes[0]
    T_upright_box = T_from_box(g, np.zeros(3))  # the box's centre frame, x along its length
    p_box = transform_points(inv_T(T_upright_box), p_upright)
    cell = np.floor((p_box / g[3:6] + 0.5) * np.array(grid)).astype(int)
    ok = np.all((cell >= 0) & (cell < np.array(grid)), axis=1)
    _, counts = np.unique(cell[ok], axis=0, return_counts=True)
    return int((counts >= min_points).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", type=Path)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--only-near", type=float, default=None, metavar="M")
    ap.add_argument("--min-points", type=int, default=100)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    det = Detector.load(args.checkpoint)
    cb = det.profile.box_center_base
    rows: list[tuple[int, int, int, FrameResult]] = []
    for root in args.data:
        ds = Dataset(root)
        inside = ImageTest(ds.sensor.lut)
        for fid in ds.ids:
            label = ds.label(fid)
            if label is None or not label.usable or len(label.robots) != 1:
                continue
            frame = ds.frame(fid)
            sample = ds.sample(fid, frame=frame, label=label)
            pts = sample.points
            if args.only_near is not None:
                g = sample.boxes[0]
                pts = pts[np.linalg.norm(pts[:, :2] - g[:2], axis=1) < args.only_near]
                sample = replace(sample, points=pts)
            dets = det.detect(pts) if len(pts) else []
            res = frame_result(sample, dets, args.min_points)
            share, top = box_in_view(frame, sample, inside)
            rows.append((share, top, robot_cells(ds, frame, label, sample), res))
    out: dict = {"data": [str(d) for d in args.data],
                 "checkpoint": str(args.checkpoint or "shipped"), "only_near_m": args.only_near,
                 "robots": len(rows),
                 "box_points_in_view": {str(k): sum(r[0] == k for r in rows) for k in range(10)},
                 "top_corners_in_view": {str(k): sum(r[1] == k for r in rows) for k in range(5)},
                 "groups": {}}
    print(f"{len(rows)} robots; box points in view (0-9): "
          f"{list(out['box_points_in_view'].values())}; top corners in view (0-4): "
          f"{list(out['top_corners_in_view'].values())}")
    out["robot_cells"] = {str(k): sum(r[2] == k for r in rows) for k in range(25)}
    print(f"robot cells of 24 shown (0-24): {list(out['robot_cells'].values())}")
    groups = [(0, lo, hi, f"box points in view {name}") for lo, hi, name in GROUPS] + \
        [(2, lo, hi, f"robot cells {name}") for lo, hi, name in CELL_GROUPS]
    for key, lo, hi, name in ((0, 0, 9, "all"), *groups):
        results = [r[3] for r in rows if lo <= r[key] <= hi]
        if not results:
            continue
        m = compute_metrics(results, cb)
        out["groups"][name] = {"robots": len(results), "ap50": json_safe(m.ap50),
                               "ap25": json_safe(m.ap25), "flip_rate": json_safe(m.flip_rate),
                               "pos_err_median_m": json_safe(m.pos_err_median_m),
                               "yaw_err_median_deg": json_safe(m.yaw_err_median_deg)}
        pos = "-" if m.pos_err_median_m is None or not np.isfinite(m.pos_err_median_m) \
            else f"{100 * m.pos_err_median_m:.1f} cm"
        print(f"{name}: {len(results)} robots ({100 * len(results) / len(rows):.0f} "
              f"%), AP@0.5 {m.ap50:.3f}, flips {100 * m.flip_rate:.1f} %, position median {pos}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
