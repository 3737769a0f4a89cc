"""The simulated headset (client_sim/): trajectories and time pairing, error and summary
arithmetic, and short sessions against a real local server (uvicorn on loopback, real
websockets) serving a random-init tiny model: they check the plumbing and the bookkeeping,
not the accuracy (the tiny model's detections mean nothing)."""

from __future__ import annotations

import asyncio
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from robocal.client_sim.captures import Truth
from robocal.client_sim.client import ClientConfig, SessionError, run_session
from robocal.client_sim.load import LoadOptions, LoadProgress, prepare_frames, run_load_async
from robocal.client_sim.pose_error import calibration_error, point_error, worst_point_error
from robocal.client_sim.records import FrameRecord
from robocal.client_sim.render import LiveRenderer, RenderAhead, RenderSpec
from robocal.client_sim.replay import DatasetReplay
from robocal.client_sim.summary import (
    convergence,
    fused_verdict,
    percentiles,
    send_rate,
    summarize,
)
from robocal.client_sim.trajectory import (
    ArmMotion,
    HeadPath,
    Localisation,
    LocalisationConfig,
    PoseBuffer,
    RobotPath,
    make_scenario,
)
from robocal.geometry.transforms import inv_T, make_T, rot_z, yaw_of
from robocal.model.synth import ArmJoint, SynthConfig, generate
from robocal.server.settings import Settings
from robocal.wire.protocol import Result
from tests.test_server_helpers import live_server, write_random_checkpoint

# -- trajectories ------------------------------------------------------------------------------


def test_robot_drives_its_loop_heading_along_the_path() -> None:
    path = RobotPath(center=(1.0, -2.0), semi_axes=(1.2, 0.8), orientation=0.4,
                     speed_mps=0.3, direction=-1, phase=1.0, t0=100.0)
    ts = np.arange(100.0, 130.0, 0.05)
    poses = [path.pose(t) for t in ts]
    xy = np.array([T[:2, 3] for T in poses])
    step = np.diff(xy, axis=0)
    speed = np.linalg.norm(step, axis=1) / 0.05
    assert speed.min() > 0.2 and speed.max() < 0.45 and abs(speed.mean() - 0.3) < 0.03
    # Heading along the motion (a Husky drives forward), base on the floor, z up.
    motion_yaw = np.arctan2(step[:, 1], step[:, 0])
    yaws = np.array([yaw_of(T[:3, :3]) for T in poses[:-1]])
    assert np.abs(np.angle(np.exp(1j * (motion_yaw - yaws)))).max() < np.radians(3)
    assert all(T[2, 3] == 0.0 and np.allclose(T[:3, 2], [0, 0, 1]) for T in poses)


def test_head_walks_around_the_robot_looking_at_it() -> None:
    robot = RobotPath(speed_mps=0.3, t0=0.0)
    head = HeadPath(robot, distance_m=2.3, distance_swing_m=0.6, t0=0.0)
    for t in np.arange(0.0, 60.0, 0.7):
        T_mc = head.pose(t)
        T_mb = robot.pose(t)
        target = T_mb[:3, :3] @ np.array(head.target_base) + T_mb[:3, 3]
        d = float(np.linalg.norm(T_mc[:2, 3] - target[:2]))
        assert 1.6 < d < 3.0
        assert 1.55 < T_mc[2, 3] < 1.75
        p_cam = inv_T(T_mc) @ np.append(target, 1.0)
        # In front of the camera, within ~8 degrees of the optical axis (the gaze wanders).
        assert p_cam[2] > 0 and math.degrees(math.atan2(np.hypot(*p_cam[:2]), p_cam[2])) < 8


def test_scenario_keeps_an_ahat_wearer_within_its_range() -> None:
    sc = make_scenario(seed=2, rate_hz=45.0, n_frames=90, max_range_m=1.0)
    assert len(sc.times()) == 90 and np.allclose(np.diff(sc.times()), 1 / 45)
    assert sc.head.distance_m + sc.head.distance_swing_m <= 1.3
    # The headset's world is y up: T_map_world takes world y to map z.
    assert np.allclose(sc.T_map_world[:3, :3] @ [0, 1, 0], [0, 0, 1])


# -- localisation and time pairing -------------------------------------------------------------


def test_pose_buffer_interpolates_between_the_reports_around_t() -> None:
    buf = PoseBuffer()
    buf.add(11.0, make_T(rot_z(0.4), [2.0, 4.0, 0.0]))
    buf.add(10.0, make_T(rot_z(0.0), [0.0, 0.0, 0.0]))  # out of order: kept sorted
    T = buf.at(10.25)
    assert np.allclose(T[:3, 3], [0.5, 1.0, 0.0]) and math.isclose(yaw_of(T[:3, :3]), 0.1)
    assert np.allclose(buf.at(11.0)[:3, 3], [2.0, 4.0, 0.0])
    assert buf.at(9.99) is None and buf.at(11.01) is None  # no reports around it
    assert np.allclose(buf.latest()[:3, 3], [2.0, 4.0, 0.0])


def test_frame_gets_the_robot_pose_at_its_own_time_not_the_latest_report() -> None:
    robot = RobotPath(speed_mps=0.5, t0=0.0)
    cfg = LocalisationConfig(rate_hz=10.0, latency_s=0.08, sigma_m=0.0, sigma_yaw_deg=0.0)
    loc = Localisation(robot, cfg, start=0.0, end=20.0)
    paired, latest = [], []
    for t in np.arange(1.0, 19.0, 0.2) + 0.013:
        truth = robot.pose(t)[:3, 3]
        paired.append(np.linalg.norm(loc.pose_for_frame(t)[:3, 3] - truth))
        # What a naive client would send: the newest report it holds at capture time.
        latest.append(np.linalg.norm(loc.received_by(t).latest()[:3, 3] - truth))
    assert max(paired) < 2e-3  # interpolation on a gently curved loop
    # The latest report is 0.08 to 0.18 s old: 4 to 9 cm behind a robot at 0.5 m/s.
    assert min(latest) > 0.03 and np.mean(latest) > 0.04


def test_pairing_uses_only_reports_that_have_arrived() -> None:
    robot = RobotPath(speed_mps=0.3, t0=0.0)
    cfg = LocalisationConfig(rate_hz=15.0, latency_s=0.05)
    loc = Localisation(robot, cfg, start=0.0, end=5.0, seed=1)
    now = 2.0
    held = loc.received_by(now)
    assert held.stamps and max(held.stamps) <= now - cfg.latency_s
    assert held.at(now) is None  # reports for "now" are still in flight
    # Waiting pairing_delay_s is enough to bracket any frame time.
    t = 2.0
    assert loc.received_by(t + cfg.pairing_delay_s).at(t) is not None
    # With noise the pairing is off by about the noise, not by the robot's motion.
    errs = [np.linalg.norm(loc.pose_for_frame(t)[:3, 3] - robot.pose(t)[:3, 3])
            for t in np.arange(0.5, 4.5, 0.1)]
    assert 0.005 < np.mean(errs) < 0.04


# -- error arithmetic ---------------------------------------------------------------------------


def test_errors_at_the_robot_at_the_origin_and_in_rotation() -> None:
    T_true = make_T(rot_z(0.7), [12.0, -25.0, 1.5])
    robot = np.array([0.5, 0.3, 0.0])  # map frame
    # A pure translation error: the same everywhere.
    e = calibration_error(make_T(np.eye(3), [0.03, 0.04, 0.0]) @ T_true, T_true, robot)
    assert math.isclose(e.at_robot_m, 0.05) and math.isclose(e.at_origin_m, 0.05)
    assert e.angle_deg < 1e-6
    # A yaw error of 0.5 deg about the robot: nothing at the robot, a lot at the far origin.
    d = math.radians(0.5)
    about_robot = make_T(np.eye(3), robot) @ make_T(rot_z(d), [0, 0, 0]) @ make_T(
        np.eye(3), -robot)
    e = calibration_error(about_robot @ T_true, T_true, robot)
    origin_dist = np.linalg.norm(T_true[:2, 3] - robot[:2])
    assert e.at_robot_m < 1e-9 and math.isclose(e.angle_deg, 0.5, rel_tol=1e-6)
    assert math.isclose(e.at_origin_m, 2 * origin_dist * math.sin(d / 2), rel_tol=1e-6)
    assert e.within(0.05, 2.0) and not e.within(0.05, 0.4)
    # Elsewhere on the robot's path the same error grows with the distance from that point.
    other = robot + [2.0, 0.0, 0.0]
    assert math.isclose(point_error(about_robot @ T_true, T_true, other),
                        2 * 2.0 * math.sin(d / 2), rel_tol=1e-6)
    assert worst_point_error(about_robot @ T_true, T_true, [robot, other]) == pytest.approx(
        2 * 2.0 * math.sin(d / 2))


# -- summary arithmetic -------------------------------------------------------------------------


def test_percentiles_and_send_rate() -> None:
    p = percentiles(list(range(1, 101)))
    assert (p.n, p.p50, p.p95, p.p99, p.mean, p.max) == (100, 50.5, 95.05, 99.01, 50.5, 100)
    assert percentiles([]).n == 0 and percentiles([]).p50 is None
    assert send_rate([0.0, 0.2, 0.4, 0.6]) == pytest.approx(5.0)
    assert send_rate([1.0]) is None


def _record(seq: int, *, answered: bool = True, err_m: float | None = None,
            err_deg: float = 0.1, dropped: int = 0, late: float = 0.0,
            error: str | None = None, status: str = "locked") -> FrameRecord:
    """A record at 5 Hz whose fused estimate is off by err_m along x (world = map here)."""
    truth = Truth(np.eye(4), make_T(np.eye(3), [0.1 * seq, 0.0, 0.0]))
    rec = FrameRecord(seq=seq, t=100 + seq * 0.2, sequence="s", nominal_at=seq * 0.2,
                      sent_at=seq * 0.2 + late, bytes=1000 + seq, encode_ms=1.0, truth=truth)
    if error is not None:
        rec.error = error
    if answered:
        T_est = make_T(rot_z(math.radians(err_deg)), [0, 0, 0]) if err_m is not None else None
        if T_est is not None:
            T_est[0, 3] = err_m
        res = {"seq": seq, "t": rec.t, "detections": [], "dropped": dropped,
               "timing": {"queue_ms": 1, "decode_ms": 1, "detect_ms": 1, "total_ms": 10.0 + seq}}
        if T_est is not None:
            res["calibration"] = {"fused": {"T_map_world": T_est.reshape(16).tolist(),
                                            "frames": seq + 1, "inliers": seq + 1,
                                            "sigma_t_m": 0.0, "sigma_yaw_deg": 0.0,
                                            "status": status}}
        rec.apply(Result.model_validate(res), rec.sent_at + 0.05 + 0.001 * seq)
    return rec


def test_summary_counts_rates_latency_and_the_verdict() -> None:
    recs = [_record(0, err_m=0.30, err_deg=5.0),
            _record(1, answered=False),
            _record(2, err_m=0.04, dropped=1),
            _record(3, err_m=0.10),  # out of bounds again: convergence starts later
            _record(4, err_m=0.02, late=0.15),
            _record(5, err_m=0.01),
            _record(6, answered=False, error="bad_frame: nope"),
            _record(7, err_m=0.01)]
    s = summarize(recs, source="test", codec="rvl", target_rate_hz=5.0, session_errors=1)
    assert (s.frames_sent, s.answered, s.dropped, s.unanswered) == (8, 6, 1, 1)
    assert s.errors == 2 and s.late_frames == 1
    assert s.bytes_per_frame == pytest.approx(1003.5)
    assert s.latency_ms.n == 6 and s.latency_ms.max == pytest.approx(57.0)
    assert s.server_ms.p50 == pytest.approx(np.median([10, 12, 13, 14, 15, 17]))
    assert s.converged_at_seq == 4
    assert s.converged_after_s == pytest.approx(0.8 + 0.15 + 0.05 + 0.004)
    f = s.fused
    # The last estimate is off by 1 cm in x and 0.1 deg of yaw about the map origin: the
    # worst point of the robot's path (x = 0 to 0.7 m) is its far end.
    far = np.array([0.7, 0.0, 0.0])
    T_last = make_T(rot_z(math.radians(0.1)), [0.01, 0, 0])
    assert f.worst_at_robot_cm == pytest.approx(
        100 * np.linalg.norm(T_last[:3, :3] @ far + T_last[:3, 3] - far))
    assert f.angle_deg == pytest.approx(0.1) and f.passed and f.frames == 8
    assert f.status == "locked"
    # Within bounds but not locked: a client would not draw it, so no pass.
    assert not fused_verdict([_record(0, err_m=0.01, status="converging")]).passed
    assert convergence(recs[:4]) is None
    assert not fused_verdict(recs[:1]).passed


def test_a_record_keeps_the_fused_estimate_and_its_sigma() -> None:
    """What the server says of its fused T_map_world, scored against the truth at the robot."""
    T_true = make_T(rot_z(0.3), [1.0, 2.0, 0.0])
    T_fused = make_T(rot_z(0.3), [1.0, 2.003, 0.0])  # 3 mm off
    truth = Truth(T_map_world=T_true, T_map_base=make_T(np.eye(3), [4.0, 0.0, 0.0]))
    rec = FrameRecord(seq=0, t=0.0, sequence="s", nominal_at=0.0, sent_at=0.0, bytes=1,
                      encode_ms=0.0, truth=truth)
    fused = {"T_map_world": T_fused.reshape(-1).tolist(), "status": "locked", "frames": 12,
             "inliers": 11, "sigma_t_m": 0.008, "sigma_yaw_deg": 0.2}
    rec.apply(Result.model_validate({
        "seq": 0, "t": 0.0, "detections": [], "calibration": {"fused": fused},
        "timing": {"queue_ms": 0, "decode_ms": 0, "detect_ms": 0, "total_ms": 1}}), 1.0)
    assert rec.fused_status == "locked" and (rec.fused_frames, rec.fused_inliers) == (12, 11)
    assert (rec.fused_sigma_t_m, rec.fused_sigma_yaw_deg) == (0.008, 0.2)
    assert rec.fused_err.at_robot_m == pytest.approx(0.003, abs=1e-9)
    # Searching: no estimate, no sigma.
    rec2 = FrameRecord(seq=1, t=0.0, sequence="s", nominal_at=0.0, sent_at=0.0, bytes=1,
                       encode_ms=0.0, truth=truth)
    rec2.apply(Result.model_validate({
        "seq": 1, "t": 0.0, "detections": [],
        "calibration": {"fused": {"status": "searching", "frames": 1, "inliers": 1,
                                  "sigma_t_m": 1.0, "sigma_yaw_deg": 10.0}},
        "timing": {"queue_ms": 0, "decode_ms": 0, "detect_ms": 0, "total_ms": 1}}), 1.0)
    assert rec2.fused_err is None and rec2.fused_sigma_t_m is None


# -- against a real server ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    # The shipped model: only verified detections calibrate, and a random model's never are.
    with live_server(Settings(device="cpu", token="sim-token")) as srv:
        yield srv


@pytest.fixture(scope="module")
def two_sequences(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """6 frames in 2 sequences (2 headset sessions with different world anchors)."""
    out = tmp_path_factory.mktemp("sim") / "ds"
    generate(out, 6, seed=5, cfg=SynthConfig(frames_per_sequence=3, p_robot_absent=0.0))
    return out


def test_replayed_session_against_a_real_server(server, two_sequences: Path) -> None:
    src = DatasetReplay(two_sequences)
    cfg = ClientConfig(url=server.ws, token="sim-token", fps=8.0, codec="rvl")
    run = asyncio.run(run_session(cfg, src))
    assert run.welcome.protocol == 1 and run.close_code == 1000
    assert not run.session_errors and run.resets == 1  # the second sequence resets
    recs = run.records
    assert [r.seq for r in recs] == list(range(6)) and all(r.truth is not None for r in recs)
    answered = [r for r in recs if r.answered]
    assert len(answered) >= 3 and all(r.error is None for r in recs)
    assert all(r.rtt_ms > 0 and r.rtt_ms >= r.server_ms * 0.5 for r in answered)
    # Each frame with a verified detection got its calibration scored against its own
    # sequence's truth; the fused one once the session left searching.
    scored = [r for r in answered if r.verified]
    assert scored and all(r.frame_err is not None for r in scored)
    assert all((r.fused_err is not None) == (r.fused_status != "searching") for r in scored)
    # A verified detection is the refined pose: millimetres from the truth; the frame's own
    # T_map_world adds the robot's simulated localisation noise (2 cm, 0.5 deg per frame).
    assert all(r.det_err_m < 0.02 and r.frame_err.at_robot_m < 0.1 for r in scored)
    # The fused estimate restarted with the second sequence.
    second = [r for r in scored if r.sequence == recs[-1].sequence]
    assert all(r.fused_frames <= 3 for r in second)
    s = summarize(recs, source=src.description, codec="rvl", target_rate_hz=8.0)
    assert s.answered + s.unanswered == 6 and s.errors == 0
    # Paced on the sensor's clock: never faster than 8 Hz and never in bursts. Slower only
    # where frames went out late (a busy machine: the server infers on the same cores), and
    # then each is counted as late, not hidden.
    assert np.diff([r.sent_at for r in recs]).min() >= 0.5 / 8.0 - 1e-3
    assert s.send_rate_hz is not None and s.send_rate_hz <= 8.0 * 1.05
    assert s.send_rate_hz >= 8.0 * 0.85 or s.late_frames > 0


def test_live_rendered_session_sends_on_the_sensor_clock(server) -> None:
    src = RenderAhead(RenderSpec(seed=1, n_frames=5, rate_hz=10.0))
    src.start()
    try:
        run = asyncio.run(run_session(
            ClientConfig(url=server.ws, token="sim-token", codec="zstd", prefill=5), src))
    finally:
        src.close()
    recs = run.records
    assert len(recs) == 5 and not run.session_errors
    assert np.allclose(np.diff([r.t for r in recs]), 0.1)  # capture times at 10 Hz
    # Sent at 10 Hz (all pre-rendered); loose bounds: the machine may be busy.
    gaps = np.diff([r.sent_at for r in recs])
    assert np.mean(gaps) == pytest.approx(0.1, rel=0.15) and 0.05 < gaps.min() < gaps.max() < 0.2
    assert all(r.truth is not None for r in recs) and any(r.answered for r in recs)


def test_wrong_token_is_a_session_error(server, two_sequences: Path) -> None:
    cfg = ClientConfig(url=server.ws, token="wrong", fps=10.0)
    with pytest.raises(SessionError, match="unauthorized|wrong token"):
        asyncio.run(run_session(cfg, DatasetReplay(two_sequences)))


def test_load_test_report(server, two_sequences: Path) -> None:
    src = DatasetReplay(two_sequences)
    frames = [src.frame(i) for i in range(3)]
    opts = LoadOptions(url=server.ws, clients=3, duration_s=1.2, fps=5.0, token="sim-token",
                       grace_s=20.0)
    encoded = prepare_frames(frames, "rvl", src.sensor)
    seen: list[LoadProgress] = []
    r = asyncio.run(run_load_async(opts, encoded, src.sensor, src.world_up, 5.0, "test",
                                   progress=seen.append))
    assert r.errors == 0 and r.frames_sent == 18 and r.offered_fps == 15.0
    # Live progress: about once a second while it runs, then the final counts.
    assert len(seen) >= 2 and [p.sent for p in seen] == sorted(p.sent for p in seen)
    assert (seen[-1].sent, seen[-1].answered, seen[-1].errors) == (18, r.answered, 0)
    assert "sent 18" in seen[-1].line()
    assert [s.sent for s in r.sessions] == [6, 6, 6]
    assert r.answered + r.unanswered == 18 and r.answered >= 3
    assert r.dropped <= r.unanswered
    assert r.latency_ms.n == r.answered and r.latency_ms.p50 <= r.latency_ms.p99
    assert r.bytes_per_frame == pytest.approx(np.mean([e.nbytes for e in encoded]), rel=0.01)
    json.loads(r.model_dump_json())  # the report is JSON


def test_load_test_counts_refused_sessions_as_errors(server, two_sequences: Path) -> None:
    src = DatasetReplay(two_sequences)
    opts = LoadOptions(url=server.ws, clients=2, duration_s=0.5, fps=5.0, token="wrong")
    encoded = prepare_frames([src.frame(0)], "zstd", src.sensor)
    r = asyncio.run(run_load_async(opts, encoded, src.sensor, src.world_up, 5.0, "test"))
    assert r.errors == 2 and r.frames_sent == 0


def test_renderer_is_deterministic_and_labels_its_truth() -> None:
    spec = RenderSpec(seed=4, n_frames=3)
    a = LiveRenderer(*spec.make(), spec.cfg, spec.seed)
    b = LiveRenderer(*spec.make(), spec.cfg, spec.seed)
    fa, fb = a.frame(2), b.frame(2)
    assert np.array_equal(fa.depth, fb.depth) and fa.depth.dtype == np.uint16
    assert (fa.depth > 0).mean() > 0.3
    sc = a.scenario
    assert np.allclose(fa.truth.T_map_base, sc.robot.pose(fa.t))
    assert np.allclose(fa.T_world_camera, inv_T(sc.T_map_world) @ sc.head.pose(fa.t))
    # The reported pose is the localisation's, off by its noise only.
    assert np.linalg.norm(fa.T_map_base[:3, 3] - fa.truth.T_map_base[:3, 3]) < 0.1

    # The arm works by default, and its joints go with the frame the robot was drawn in.
    assert fa.joints == a.arm.at(fa.t) and len(fa.joints) == 7


# iiwa-like: seven joints about +-2-3 rad, and one whose limits pin it (a fixed joint).
_JOINTS = [ArmJoint(0, i, f"j{i}", -lim, lim, 0.1 * i)
           for i, lim in enumerate((2.967, 2.094, 2.967, 2.094, 2.967, 2.094, 3.054))]


def test_arm_motion_holds_moves_and_stays_within_its_limits() -> None:
    joints = [*_JOINTS, ArmJoint(0, 9, "pinned", 0.0, 0.0, 0.0)]
    arm = ArmMotion.draw(joints, np.random.default_rng(3), t0=100.0, duration_s=120.0,
                         max_speed_rad_s=1.0)
    assert arm.names == tuple(f"j{i}" for i in range(7))  # the pinned joint is not moved
    assert arm.at(0.0) == arm.at(100.0) == {j.name: j.default for j in _JOINTS}
    ts = np.arange(100.0, 225.0, 0.01)
    q = np.array([list(arm.at(t).values()) for t in ts])
    lo, hi = np.array([j.lower for j in _JOINTS]), np.array([j.upper for j in _JOINTS])
    assert (q >= 0.9 * lo - 1e-9).all() and (q <= 0.9 * hi + 1e-9).all()
    speed = np.abs(np.diff(q, axis=0)) / 0.01
    assert speed.max() <= 1.0 + 1e-3  # no joint faster than asked, moves eased in and out
    moving = (speed > 1e-6).any(axis=1)
    assert 0.2 < moving.mean() < 0.8  # it holds poses, and it moves between them
    assert arm.times[-1] >= 220.0 and arm.at(1e6) == arm.at(arm.times[-1])
    same = ArmMotion.draw(joints, np.random.default_rng(3), t0=100.0, duration_s=120.0)
    assert same.times == arm.times and np.array_equal(same.poses, arm.poses)


def test_live_renderer_moves_the_arm_and_models_the_sensor() -> None:
    spec = RenderSpec(seed=4, n_frames=200, rate_hz=5.0)  # 40 s: the arm moves in it
    working = LiveRenderer(*spec.make(), spec.cfg, spec.seed)
    held = LiveRenderer(*spec.make(), replace(spec.cfg, arm="transport"), spec.seed,
                        send_joints=False)
    assert working.tof is not None  # synth-3's sensor: the full time-of-flight model
    k = next(k for k in range(200)
             if any(abs(v - held.arm.at(0.0)[n]) > 0.5 for n, v in
                    working.arm.at(spec.make()[0].t0 + k / 5.0).items()))
    fw, fh = working.frame(k), held.frame(k)
    assert fh.joints is None and fw.joints is not None
    assert np.array_equal(fw.truth.T_map_base, fh.truth.T_map_base)
    assert (fw.depth != fh.depth).mean() > 0.001  # the arm is elsewhere in the image
    basic = LiveRenderer(*spec.make(), replace(spec.cfg, tof="basic"), spec.seed)
    assert basic.tof is None and not np.array_equal(basic.frame(k).depth, fw.depth)


def test_sim_options_choose_the_live_arm_and_joints() -> None:
    from robocal.client_sim.sim import SimOptions, make_source

    default = make_source(SimOptions(url="ws://x/v1/stream"))
    held = make_source(SimOptions(url="ws://x/v1/stream", arm_working=False, send_joints=False))
    assert isinstance(default, RenderAhead) and isinstance(held, RenderAhead)
    assert (default.spec.cfg.arm, default.spec.send_joints) == ("random", True)
    assert (held.spec.cfg.arm, held.spec.send_joints) == ("transport", False)
    assert held.spec.cfg.tof == default.spec.cfg.tof == "full"


# -- the commands -------------------------------------------------------------------------------


def test_sim_command_replays_and_plots(server, two_sequences: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from robocal.cli import app

    res = CliRunner().invoke(app, ["sim", "--url", server.ws, "--token", "sim-token",
                                   "--dataset", str(two_sequences), "--fps", "10",
                                   "--plot", str(tmp_path / "s.png"),
                                   "--json", str(tmp_path / "s.json")])
    # The random model's fused calibration is judged, and fails: sim says FAIL and exits 1.
    assert res.exit_code == (1 if "FAIL" in res.output else 0), res.output
    assert "summary" in res.output and "round trip ms" in res.output
    assert (tmp_path / "s.png").stat().st_size > 10_000
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["frames_sent"] == 6 and summary["errors"] == 0


@pytest.mark.slow
def test_demo_runs_end_to_end_with_a_server_process(tmp_path: Path) -> None:
    """The demo's plumbing (server child process, renderer, stream, verdict, exit code) with
    the tiny random model: it runs and judges; only the shipped model can pass."""
    from rich.console import Console

    from robocal.client_sim.demo import DemoOptions, run_demo

    ckpt = write_random_checkpoint(tmp_path / "tiny.pt")
    console = Console(record=True, width=140)
    code = run_demo(DemoOptions(checkpoint=ckpt, frames=6, seed=1), console)
    text = console.export_text()
    assert code in (0, 1), text
    assert "server ready" in text and "6 frames rendered" in text and "demo finished" in text
    assert ("PASS" in text) == (code == 0) and ("FAIL" in text or "no fused" in text) == (code == 1)
