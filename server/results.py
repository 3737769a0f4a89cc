"""The model's answer about one frame -> the protocol's ``Result`` (world frame).

Detections go from the upright frame the detector ran in to the world through
``robocal.geometry.upright.detection_to_world``. With the robot's ``T_map_base``, the best
detection (if it scores at least ``min_score``) gives the frame's ``T_map_world`` and joins the
session's fusion (server/calibration.py).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from robocal.geometry.transforms import T_to_list, inv_T, transform_points
from robocal.geometry.upright import detection_to_world
from robocal.server.calibration import SessionCalibration
from robocal.server.prep import UprightCloud
from robocal.server.worker import Inference
from robocal.wire.protocol import (
    Calibration,
    Detection,
    Fit,
    FrameCalibration,
    Fused,
    Result,
    Timing,
)

UNKNOWN_SIGMA_T_M = 1e6  # sigma_t_m while searching with no verified frame
UNKNOWN_SIGMA_YAW_DEG = 180.0


@dataclass
class WorldDetection:
    msg: Detection  # what the client gets
    T_world_base: np.ndarray  # (4,4), refined where the detection was fitted
    sigma_pos_m: float  # one-sigma position uncertainty of the refined pose (per axis)
    sigma_yaw_rad: float


def world_detections(cloud: UprightCloud, found: Sequence[Any], fits: Sequence[Any] = ()
                     ) -> list[WorldDetection]:
    """The detector's detections (model.detector.Detection, upright frame, best first) as
    protocol Detections in the world. A fitted one (model.refine.PoseFit, in the same order)
    is placed at its refined pose, its box moved with it, and carries ``verified``/``fit``."""
    out = []
    for k, d in enumerate(found):
        f = fits[k] if k < len(fits) else None
        T_ub = d.T_upright_base if f is None else f.T_upright_base
        # The box keeps its offset from the base: it moves with the refined pose.
        center_u = transform_points(T_ub @ inv_T(d.T_upright_base), d.box[None, :3])[0]
        T_world_base, center = detection_to_world(cloud.T_world_upright, T_ub, center_u,
                                                  d.box[3:6])
        msg = Detection(score=float(d.score), center=center.tolist(),
                        size=[float(x) for x in d.box[3:6]], T_world_base=T_to_list(T_world_base),
                        verified=bool(f is not None and f.verified),
                        fit=None if f is None else Fit(**f.fit_dict))
        out.append(WorldDetection(msg, T_world_base, 1.0 if f is None else f.sigma_pos_m,
                                  1.0 if f is None else f.sigma_yaw_rad))
    return out


def fused_of(cal: SessionCalibration) -> Fused:
    """The session's fused calibration as the protocol's ``Fused``: no T_map_world while
    searching; with nothing fused yet, finite sentinels for the unbounded uncertainty (JSON
    has no infinity) that no lock threshold can pass."""
    est, status = cal.fused, cal.status
    if est is None or status == "searching":
        return Fused(T_map_world=None, status="searching", frames=len(cal),
                     inliers=0 if est is None else est.inliers,
                     sigma_t_m=UNKNOWN_SIGMA_T_M if est is None else est.sigma_t_m,
                     sigma_yaw_deg=UNKNOWN_SIGMA_YAW_DEG if est is None else est.sigma_yaw_deg)
    return Fused(T_map_world=T_to_list(est.T_map_world), status=status, frames=est.frames,
                 inliers=est.inliers, sigma_t_m=est.sigma_t_m, sigma_yaw_deg=est.sigma_yaw_deg)


def frame_calibration(cloud: UprightCloud, found: Sequence[WorldDetection],
                      cal: SessionCalibration, min_score: float) -> Calibration | None:
    """This frame's calibration and the session's fused one; None without T_map_base.

    Only the best *verified* detection (scoring at least ``min_score``) calibrates, weighed by
    its measured uncertainty plus the robot's localisation noise. The fused estimate is given
    from the first frame with T_map_base, ``status`` searching (no T_map_world) until enough
    verified frames agree.
    """
    if cloud.T_map_base is None:
        return None
    frame_cal = None
    best = next((d for d in found if d.msg.verified and d.msg.score >= min_score), None)
    if best is not None:
        T_map_world = cal.add(cloud.T_map_base, best.T_world_base, best.sigma_pos_m,
                              best.sigma_yaw_rad)
        frame_cal = FrameCalibration(T_map_world=T_to_list(T_map_world))
    fused = fused_of(cal)
    return Calibration(frame=frame_cal, fused=fused)


def make_result(inference: Inference, t_received: float, cal: SessionCalibration,
                min_score: float, dropped: int) -> Result:
    """The Result of one frame. ``t_received``: perf_counter when its message arrived (the
    start of total_ms); ``dropped``: frames of the session replaced since its last result."""
    cloud: UprightCloud = inference.prepared
    found = world_detections(cloud, inference.detections, inference.fits)
    calibration = frame_calibration(cloud, found, cal, min_score)
    total_s = time.perf_counter() - t_received
    timing = Timing(queue_ms=inference.queue_s * 1e3, decode_ms=inference.decode_s * 1e3,
                    detect_ms=inference.detect_s * 1e3, total_ms=total_s * 1e3,
                    verify_ms=inference.verify_s * 1e3)
    return Result(seq=cloud.seq, t=cloud.t, detections=[d.msg for d in found],
                  calibration=calibration, timing=timing, dropped=dropped)
