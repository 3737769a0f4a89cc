"""The model's answer about one frame -> the protocol's ``Result`` (world frame).

Detections go from the upright frame the detector ran in to the world through
``robocal.geometry.upright.detection_to_world``. With the robot's ``T_map_base``, the best
detection (if it scores at least ``min_score``) gives the frame's ``T_map_world`` and joins the
session's fusion (server/calibration.py).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from robocal.server.calibration import SessionCalibration
from robocal.server.prep import UprightCloud
from robocal.server.worker import Inference

from robocal.geometry.transforms import T_to_list
from robocal.geometry.upright import detection_to_world
from robocal.wire.protocol import Calibration, Detection, FrameCalibration, Fused, Result, Timing


def world_detections(cloud: UprightCloud, found: Sequence[Any]
                     ) -> list[tuple[Detection, np.ndarray]]:
    """The detector's detections (model.detector.Detection, upright frame, best first) as
    protocol Detections in the world, each with its T_world_base (4,4)."""
    out = []
    for d in found:
        T_world_base, center = detection_to_world(cloud.T_world_upright, d.T_upright_base,
                                                  d.box[:3], d.box[3:6])
        out.append((Detection(score=float(d.score), center=center.tolist(),
                              size=[float(x) for x in d.box[3:6]],
                              T_world_base=T_to_list(T_world_base)), T_world_base))
    return out


def frame_calibration(cloud: UprightCloud, found: Sequence[tuple[Detection, np.ndarray]],
                      cal: SessionCalibration, min_score: float) -> Calibration | None:
    """This frame's calibration and the session's fused one; None without T_map_base (or
    while there is neither)."""
    if cloud.T_map_base is None:
        return None
    frame_cal = None
    if found and found[0][0].score >= min_score:
        T_map_world = cal.add(cloud.T_map_base, found[0][1])
        frame_cal = FrameCalibration(T_map_world=T_to_list(T_map_world))
    est = cal.fused
    fused = None if est is None else Fused(
        T_map_world=T_to_list(est.T_map_world), frames=est.frames,
        inliers=est.inliers, sigma_t_m=est.sigma_t_m, sigma_yaw_deg=est.sigma_yaw_deg)
    if frame_cal is None and fused is None:
        return None
    return Calibration(frame=frame_cal, fused=fused)


def make_result(inference: Inference, t_received: float, cal: SessionCalibration,
                min_score: float, dropped: int) -> Result:
    """The Result of one frame. ``t_received``: perf_counter when its message arrived (the
    start of total_ms); ``dropped``: frames of the session replaced since its last result."""
    cloud: UprightCloud = inference.prepared
    found = world_detections(cloud, inference.detections)
    calibration = frame_calibration(cloud, found, cal, min_score)
    total_s = time.perf_counter() - t_received
    timing = Timing(queue_ms=inference.queue_s * 1e3, decode_ms=inference.decode_s * 1e3,
                    detect_ms=inference.detect_s * 1e3, total_ms=total_s * 1e3)
    return Result(seq=cloud.seq, t=cloud.t, detections=[d for d, _ in found],
                  calibration=calibration, timing=timing, dropped=dropped)
