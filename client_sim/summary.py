"""A session's figures: latency percentiles, rates, drops, and the calibration's error.

Pure arithmetic over FrameRecords (client_sim/records.py), unit-tested in
tests/test_client_sim.py. The verdict on the calibration is the fused T_map_world of the last
answered frame, scored at the robot (the worst over every position the robot took in that
session) and in rotation; its error at the world's origin is reported beside it, not judged
(client_sim/pose_error.py says why).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel

from robocal.client_sim.pose_error import worst_point_error
from robocal.client_sim.records import FrameRecord

# The bar for a good calibration: at the robot, and in rotation.
PASS_AT_ROBOT_M = 0.05
PASS_ANGLE_DEG = 2.0


class Percentiles(BaseModel):
    n: int
    p50: float | None = None
    p95: float | None = None
    p99: float | None = None
    mean: float | None = None
    max: float | None = None


def percentiles(values: Sequence[float]) -> Percentiles:
    """p50 / p95 / p99 by linear interpolation between order statistics (numpy's default)."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if v.size == 0:
        return Percentiles(n=0)
    p50, p95, p99 = (float(x) for x in np.percentile(v, [50, 95, 99]))
    return Percentiles(n=int(v.size), p50=p50, p95=p95, p99=p99, mean=float(v.mean()),
                       max=float(v.max()))


class ErrorStats(BaseModel):
    """Per-frame errors (each frame's own T_map_world, before any fusion)."""

    n: int
    at_robot_cm_median: float | None = None
    at_robot_cm_p90: float | None = None
    angle_deg_median: float | None = None
    angle_deg_p90: float | None = None


class FusedVerdict(BaseModel):
    at_robot_cm: float  # at the robot's position of the last answered frame
    worst_at_robot_cm: float  # the worst over all the robot's positions in the session
    at_origin_cm: float
    angle_deg: float
    frames: int
    inliers: int
    max_cm: float = PASS_AT_ROBOT_M * 100
    max_deg: float = PASS_ANGLE_DEG
    status: str = "searching"  # the server's fused status (PROTOCOL.md) with that estimate
    passed: bool


class SessionSummary(BaseModel):
    source: str
    codec: str
    target_rate_hz: float
    send_rate_hz: float | None
    duration_s: float
    frames_sent: int
    answered: int
    dropped: int  # replaced by a newer frame while waiting (the results' ``dropped``)
    unanswered: int  # sent, never answered (replaced, or cut off when the session ended)
    errors: int  # error messages, for frames or for the session
    late_frames: int  # sent more than half a frame interval after the sensor's clock
    frames_with_detection: int
    bytes_per_frame: float | None
    latency_ms: Percentiles  # round trip: sent -> result received
    server_ms: Percentiles  # the server's own total_ms
    detection_err_cm_median: float | None = None
    frame_error: ErrorStats
    fused: FusedVerdict | None = None
    converged_at_seq: int | None = None  # from this frame on the fused error stayed in bounds
    converged_after_s: float | None = None  # ... this long after the session's first frame


def send_rate(sent_at: Sequence[float]) -> float | None:
    """Frames per second between the first and the last send."""
    if len(sent_at) < 2 or sent_at[-1] <= sent_at[0]:
        return None
    return (len(sent_at) - 1) / (sent_at[-1] - sent_at[0])


def _median(v: Sequence[float]) -> float | None:
    return float(np.median(v)) if len(v) else None


def _p90(v: Sequence[float]) -> float | None:
    return float(np.percentile(v, 90)) if len(v) else None


def convergence(records: Sequence[FrameRecord], max_m: float = PASS_AT_ROBOT_M,
                max_deg: float = PASS_ANGLE_DEG) -> FrameRecord | None:
    """The first answered record after which every answered record's fused error is within
    bounds (None if the last one is not)."""
    scored = [r for r in records if r.fused_err is not None]
    first = None
    for r in reversed(scored):
        if not r.fused_err.within(max_m, max_deg):
            break
        first = r
    return first


def fused_verdict(records: Sequence[FrameRecord], max_m: float = PASS_AT_ROBOT_M,
                  max_deg: float = PASS_ANGLE_DEG) -> FusedVerdict | None:
    """The last fused estimate against the truth of its session (the frames of its sequence)."""
    last = next((r for r in reversed(records) if r.fused_err is not None), None)
    if last is None or last.T_fused is None or last.truth is None:
        return None
    path = [r.truth.robot_in_map for r in records
            if r.sequence == last.sequence and r.truth is not None]
    worst = worst_point_error(last.T_fused, last.truth.T_map_world, path)
    e = last.fused_err
    return FusedVerdict(at_robot_cm=e.at_robot_m * 100, worst_at_robot_cm=worst * 100,
                        at_origin_cm=e.at_origin_m * 100, angle_deg=e.angle_deg,
                        frames=last.fused_frames, inliers=last.fused_inliers,
                        max_cm=max_m * 100, max_deg=max_deg, status=last.fused_status,
                        passed=worst <= max_m and e.angle_deg <= max_deg
                        and last.fused_status == "locked")


def summarize(records: Sequence[FrameRecord], *, source: str, codec: str,
              target_rate_hz: float, session_errors: int = 0,
              max_m: float = PASS_AT_ROBOT_M, max_deg: float = PASS_ANGLE_DEG
              ) -> SessionSummary:
    recs = sorted(records, key=lambda r: r.seq)
    answered = [r for r in recs if r.answered]
    sent_at = [r.sent_at for r in recs]
    frame_errs = [r.frame_err for r in answered if r.frame_err is not None]
    det_errs = [r.det_err_m * 100 for r in answered if r.det_err_m is not None]
    late = sum(1 for r in recs if r.late_s > 0.5 / target_rate_hz)
    last_seq = recs[-1].sequence if recs else ""
    session = [r for r in recs if r.sequence == last_seq]
    conv = convergence(session, max_m, max_deg)
    duration = (max([r.answered_at or r.sent_at for r in recs]) - recs[0].sent_at
                if recs else 0.0)
    return SessionSummary(
        source=source, codec=codec, target_rate_hz=target_rate_hz,
        send_rate_hz=send_rate(sent_at), duration_s=duration,
        frames_sent=len(recs), answered=len(answered),
        dropped=sum(r.dropped for r in answered),
        unanswered=sum(1 for r in recs if not r.answered and r.error is None),
        errors=session_errors + sum(1 for r in recs if r.error is not None),
        late_frames=late,
        frames_with_detection=sum(1 for r in answered if r.detections),
        bytes_per_frame=float(np.mean([r.bytes for r in recs])) if recs else None,
        latency_ms=percentiles([r.rtt_ms for r in answered]),
        server_ms=percentiles([r.server_ms for r in answered]),
        detection_err_cm_median=_median(det_errs),
        frame_error=ErrorStats(
            n=len(frame_errs),
            at_robot_cm_median=_median([e.at_robot_m * 100 for e in frame_errs]),
            at_robot_cm_p90=_p90([e.at_robot_m * 100 for e in frame_errs]),
            angle_deg_median=_median([e.angle_deg for e in frame_errs]),
            angle_deg_p90=_p90([e.angle_deg for e in frame_errs])),
        fused=fused_verdict(session, max_m, max_deg),
        converged_at_seq=conv.seq if conv is not None else None,
        converged_after_s=(conv.answered_at - session[0].sent_at
                           if conv is not None and conv.answered_at is not None else None),
    )
