"""One sent frame and what came back for it, scored against the truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robocal.client_sim.captures import Truth
from robocal.client_sim.pose_error import PoseError, calibration_error
from robocal.geometry.transforms import T_from_list, inv_T
from robocal.wire.protocol import Error, Result


@dataclass
class FrameRecord:
    seq: int
    t: float  # the frame's capture time (sensor clock)
    sequence: str
    nominal_at: float  # perf_counter when the sensor's clock says to send it
    sent_at: float  # perf_counter just after it was handed to the socket
    bytes: int  # the whole message
    encode_ms: float
    truth: Truth | None
    # The answer (None while unanswered; a replaced frame is never answered).
    answered_at: float | None = None
    detections: int = 0
    verified: int = 0  # detections the server verified against the robot's model
    score: float | None = None  # the best detection's
    det_err_m: float | None = None  # best detection's base position vs the truth, world frame
    T_world_base: np.ndarray | None = None  # the best detection's base pose
    frame_err: PoseError | None = None  # this frame's own T_map_world
    fused_err: PoseError | None = None  # the session's fused T_map_world after this frame
    fused_status: str = "searching"  # PROTOCOL.md: searching, converging, locked
    T_fused: np.ndarray | None = None
    fused_frames: int = 0
    fused_inliers: int = 0
    fused_sigma_t_m: float | None = None  # the server's one-sigma claims for T_fused
    fused_sigma_yaw_deg: float | None = None
    server_ms: float | None = None  # the server's total_ms
    dropped: int = 0  # frames replaced before this answer (the result's ``dropped``)
    error: str | None = None  # an error message for this frame: "code: message"

    @property
    def answered(self) -> bool:
        return self.answered_at is not None

    @property
    def rtt_ms(self) -> float | None:
        return None if self.answered_at is None else (self.answered_at - self.sent_at) * 1e3

    @property
    def late_s(self) -> float:
        return self.sent_at - self.nominal_at

    def apply(self, result: Result, received_at: float) -> None:
        """Take in the frame's result; score it if the truth is known."""
        self.answered_at = received_at
        self.detections = len(result.detections)
        self.verified = sum(d.verified for d in result.detections)
        self.server_ms = result.timing.total_ms
        self.dropped = result.dropped
        truth = self.truth
        if result.detections:
            best = result.detections[0]
            self.score = best.score
            self.T_world_base = np.asarray(best.T_world_base, dtype=np.float64).reshape(4, 4)
            if truth is not None:
                T_wb_true = inv_T(truth.T_map_world) @ truth.T_map_base
                self.det_err_m = float(np.linalg.norm(self.T_world_base[:3, 3]
                                                      - T_wb_true[:3, 3]))
        cal = result.calibration
        if cal is None:
            return
        if cal.frame is not None and truth is not None:
            self.frame_err = calibration_error(T_from_list(cal.frame.T_map_world),
                                               truth.T_map_world, truth.robot_in_map)
        if cal.fused is not None:
            self.fused_status = cal.fused.status
        if cal.fused is not None and cal.fused.T_map_world is not None:  # absent: searching
            self.T_fused = T_from_list(cal.fused.T_map_world)
            self.fused_frames, self.fused_inliers = cal.fused.frames, cal.fused.inliers
            self.fused_sigma_t_m = cal.fused.sigma_t_m
            self.fused_sigma_yaw_deg = cal.fused.sigma_yaw_deg
            if truth is not None:
                self.fused_err = calibration_error(self.T_fused, truth.T_map_world,
                                                   truth.robot_in_map)

    def apply_error(self, err: Error) -> None:
        self.error = f"{err.code}: {err.message}"
