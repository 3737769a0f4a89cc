"""Which robots' headings the depth cannot tell, and the bound that puts on any detector.

    python benchmarks/eval_heading_bound.py DATASET [DATASET ...] [--json OUT]

For each labelled robot the robot alone is rendered twice through the frame's own sensor,
from the frame's own camera: at the true pose, and turned round in place (180 degrees about
the vertical axis through the base frame's origin, about which the Husky is nearly
symmetric; ROBOT.md's box is not centred there, so the turned robot's box lies 2 x 0.155 m
along the robot from the true one, IoU about 0.6, and facing backwards it is no match),
with the frame's own arm joints in both. A pixel *tells the two apart* if

- the frame shows the robot there (its ``robot_mask``, a return within the sensor's range)
  and the turned-round robot would not put its surface within ``tau`` of that return, or
- the frame shows something farther than the turned-round robot's surface there, or no
  return at all (on a pixel the sensor ever returns on), where the turned-round robot would
  be within the sensor's range.

Everything else (the room, occluders, the image's edges, the range cut) is the frame's own,
so what is left is the difference the robot itself makes. A robot with fewer than ``k``
such pixels looks the same (to the depth's noise) facing either way: no detector can tell
its heading from this frame better than a guess. With the joints held, the turned-round
hypothesis is the most constrained one (a detector is not told the joints; with the arm free,
more robots would look the same), so the count of such robots is a *lower* bound, and the
bounds below are *upper* bounds on what any detector that gives one heading per robot can
reach, in expectation over headings that are uniform (as the composites' are; the synthetic
sets' prior was not checked):

- recall at any IoU, with a match needing the heading within 90 degrees, as robocal's AP
  does: at most 1 - n_same / (2 n);
- so AP@0.5 at most that, and heading flips at least n_same / (2 n) of the robots.

Only robots the evaluation counts take part (at least ``--min-points`` cloud points in the
box, as ``model.evaluate``'s "hard" rule); frames with one robot. A round trip checks the
frames: the true pose's render must cover the frame's ``robot_mask`` and match its depth to
the noise (``true_render`` in the output).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from robocal.geometry.boxes import points_in_box
from robocal.geometry.transforms import T_from_list, make_T, rot_z
from robocal.model.dataset import Dataset
from robocal.model.profiles import load_profile

TAUS_M = (0.02, 0.05)
KS = (10, 30, 100)


def T_turned_about(about_base: np.ndarray) -> np.ndarray:
    """The base turned 180 degrees about the vertical axis through ``about_base`` (x, y in
    the base frame): p' = R_pi (p - c) + c = R_pi p + 2 c."""
    return make_T(rot_z(np.pi), [2.0 * about_base[0], 2.0 * about_base[1], 0.0])


def telling_pixels(obs: np.ndarray, robot: np.ndarray, live: np.ndarray, v_turn: np.ndarray,
                   lo: float, hi: float, tau: float) -> int:
    """Pixels that tell the true pose from the turned-round one (module docstring).

    obs (H,W) the frame's depth in metres (0: no return); robot (H,W) its robot_mask; live
    (H,W) pixels the sensor ever returns on; v_turn (H,W) the turned robot's render, depth
    values in the sensor's kind (inf: no robot there); lo, hi the sensor's range. The true
    pose's render is not needed: the frame itself shows it."""
    in_range = (obs >= lo) & (obs <= hi)
    seen = robot & in_range
    turn_here = np.isfinite(v_turn) & (v_turn >= lo) & (v_turn <= hi)
    a = seen & ~(turn_here & (np.abs(v_turn - obs) <= tau))
    b = ~robot & live & turn_here & ((in_range & (v_turn < obs - tau)) | (obs == 0))
    return int(a.sum() + b.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", type=Path)
    ap.add_argument("--profile", default="husky_iiwa")
    ap.add_argument("--min-points", type=int, default=100)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from robocal.model.synth import Scene, SynthConfig

    profile = load_profile(args.profile)
    T_base_turned = T_turned_about(np.zeros(3))  # about the base origin
    rows: list[dict] = []
    t0 = time.perf_counter()
    for root in args.data:
        ds = Dataset(root)
        sensor = ds.sensor
        scene = Scene(profile, sensor, SynthConfig())
        scene.add_robot()
        ids = list(ds.ids)
        frames = [ds.frame(f) for f in ids]
        live = np.zeros((sensor.height, sensor.width), dtype=bool)
        for fr in frames:
            live |= fr.depth > 0
        planar = sensor.depth_kind == "planar"
        for fid, fr in zip(ids, frames, strict=True):
            label = ds.label(fid)
            if label is None or not label.usable or len(label.robots) != 1:
                continue
            sample = ds.sample(fid, frame=fr, label=label)
            n_box = int(points_in_box(sample.points, sample.boxes[0]).sum())
            if n_box < args.min_points:
                continue
            T_map_world = T_from_list(label.extra["truth"]["T_map_world"])
            T_map_base = T_map_world @ label.robots[0].T_world_base
            T_map_camera = T_map_world @ fr.T_world_camera
            scene.set_joints(label.extra.get("joints", {}))
            vals = []
            for T in (T_map_base, T_map_base @ T_base_turned):
                scene.set_robot_pose(T)
                dist, hit_ids = scene.render(T_map_camera)
                hit = np.isin(hit_ids, list(scene.robot_ids)) & np.isfinite(dist)
                v = np.where(hit, dist / scene.ray_norm if planar else dist, np.inf)
                vals.append(v.astype(np.float64))
            obs = fr.depth.astype(np.float64) * sensor.depth_unit_m
            mask = fr.robot_mask & (obs > 0)
            covered = float(np.isfinite(vals[0])[mask].mean()) if mask.any() else float("nan")
            err = np.abs(vals[0] - obs)[mask & np.isfinite(vals[0])]
            row = {"data": str(root), "frame": fid, "box_points": n_box,
                   "robot_pixels": int(mask.sum()),
                   "true_render": {"covered": covered,
                                   "abs_err_median_m": float(np.median(err)) if err.size
                                   else None}}
            for tau in TAUS_M:
                row[f"telling_tau{int(tau * 100)}cm"] = telling_pixels(
                    obs, fr.robot_mask, live, vals[1], sensor.min_m, sensor.max_m, tau)
            rows.append(row)
        scene.p.disconnect(physicsClientId=scene.cid)
        print(f"{root}: {sum(r['data'] == str(root) for r in rows)} robots "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    n = len(rows)
    summary: dict = {"robots": n}
    for tau in TAUS_M:
        key = f"telling_tau{int(tau * 100)}cm"
        for k in KS:
            same = sum(r[key] < k for r in rows)
            summary[f"tau {int(tau * 100)} cm, k {k}"] = {
                "look_the_same": same, "recall_at_most": 1 - same / (2 * n) if n else None,
                "flips_at_least": same / (2 * n) if n else None}
    cov = [r["true_render"]["covered"] for r in rows if np.isfinite(r["true_render"]["covered"])]
    errs = [r["true_render"]["abs_err_median_m"] for r in rows
            if r["true_render"]["abs_err_median_m"] is not None]
    summary["true_render_covered_median"] = float(np.median(cov)) if cov else None
    summary["true_render_abs_err_median_m"] = float(np.median(errs)) if errs else None
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.write_text(json.dumps({"data": [str(d) for d in args.data],
                                         "summary": summary, "robots": rows}, indent=1))


if __name__ == "__main__":
    main()
