"""Registration implementations compared on the same starts (docs/benchmarks.md).

    python benchmarks/bench_refine.py DATASET [--json OUT]

For each robot frame of DATASET: the shipped detector's best detection is the start; the
robot's rigid surface model (model/robot_model.py, visible part from the camera, 2.5 cm
samples) is registered to the observed points near it by
- ``own-4dof``: model/refine.py's robust point-to-plane ICP in x, y, z, yaw (one start, the
  detector's heading: the core of PoseFitter without its other starts),
- ``small_gicp-plane`` / ``small_gicp-gicp``: small_gicp's PLANE_ICP and GICP (6 DoF), the
  result projected to 4 DoF (roll and pitch dropped),
- ``open3d-plane-tukey``: open3d's point-to-plane ICP with a Tukey robust kernel (6 DoF,
  projected), using the model's own normals,
each with the same correspondence distance schedule's widest and narrowest settings; and the
whole of ``PoseFitter.fit`` as the server runs it (every start, verification). Reported:
the share of frames within 2 cm / 2 degrees of the truth, the median error, the median CPU
time (process time, single-threaded: it holds on a shared machine, unlike wall time).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from robocal.geometry.transforms import inv_T, make_T, rot_z, wrap_angle, yaw_of
from robocal.model.dataset import Dataset
from robocal.model.detector import Detector
from robocal.model.refine import PoseFitter, _Nearest


def to_4dof(T: np.ndarray) -> np.ndarray:
    return make_T(rot_z(yaw_of(T[:3, :3])), T[:3, 3])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import open3d as o3d
    import small_gicp

    det = Detector.load()
    prof = det.profile
    fitter = PoseFitter.for_profile(prof)
    P, N = fitter._rigid
    cfg = fitter.cfg
    ds = Dataset(args.data)

    def own(near, T0):
        tree = _Nearest(near)
        x = np.array([*T0[:3, 3], yaw_of(T0[:3, :3])])
        x, _, _, _ = fitter._icp(tree, near, P, N, x, cfg.coarse_iters, cfg.coarse_corr_m)
        x, _, _, _ = fitter._icp(tree, near, P, N, x, cfg.fine_iters, cfg.fine_corr_m)
        return make_T(rot_z(x[3]), x[:3])

    def visible_model(T0):
        Pw = P @ T0[:3, :3].T + T0[:3, 3]
        vis = fitter._visible(Pw)
        return P[vis], N[vis]

    def sg(kind):
        def run(near, T0):
            src, _ = visible_model(T0)
            T = T0
            for d in (cfg.coarse_corr_m[0], cfg.fine_corr_m[1]):
                r = small_gicp.align(near, src, T, registration_type=kind,
                                     downsampling_resolution=0.02,
                                     max_correspondence_distance=d, max_iterations=30)
                T = r.T_target_source
            return to_4dof(T)
        return run

    def o3d_plane(near, T0):
        src_p, src_n = visible_model(T0)
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_p))
        src.normals = o3d.utility.Vector3dVector(src_n)
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(near))
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=20))
        T = T0
        for d in (cfg.coarse_corr_m[0], cfg.fine_corr_m[1]):
            est = o3d.pipelines.registration.TransformationEstimationPointToPlane(
                o3d.pipelines.registration.TukeyLoss(k=d / 2))
            r = o3d.pipelines.registration.registration_icp(
                src, tgt, d, T, est,
                o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30))
            T = r.transformation
        return to_4dof(T)

    def full(near, T0, cloud):
        return fitter.fit(cloud, T0).T_upright_base

    methods = {"PoseFitter.fit (all starts + verification)": full, "own-4dof": own,
               "small_gicp-plane": sg("PLANE_ICP"),
               "small_gicp-gicp": sg("GICP"), "open3d-plane-tukey": o3d_plane}
    res = {k: {"pos": [], "yaw": [], "ms": []} for k in methods}
    for fid in ds.ids:
        label = ds.label(fid)
        if label is None or not label.robots:
            continue
        s = ds.sample(fid, label=label)
        dets = det.detect(s.points)
        if not dets:
            continue
        T_true = inv_T(s.T_world_upright) @ label.robots[0].T_world_base
        T0 = dets[0].T_upright_base
        near = fitter._crop(s.points.astype(np.float64), T0)
        for k, fn in methods.items():
            # CPU time of this process, not wall time: the figure holds on a shared machine
            t0 = time.process_time()
            T = fn(near, T0, s.points) if fn is full else fn(near, T0)
            res[k]["ms"].append(1000 * (time.process_time() - t0))
            res[k]["pos"].append(float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])))
            res[k]["yaw"].append(float(np.degrees(abs(wrap_angle(
                yaw_of(T[:3, :3]) - yaw_of(T_true[:3, :3]))))))
    out = {}
    for k, r in res.items():
        pos, yaw = np.array(r["pos"]), np.array(r["yaw"])
        out[k] = {"frames": len(pos), "within_2cm_2deg": float(np.mean((pos < 0.02) & (yaw < 2))),
                  "pos_median_m": float(np.median(pos)), "yaw_median_deg": float(np.median(yaw)),
                  "cpu_ms_median": float(np.median(r["ms"]))}
        print(f"{k:44s} {out[k]}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
