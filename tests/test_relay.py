"""The relay's robot side (interpolation, staleness, the clock) and the relay end to end."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from robocal.geometry.transforms import make_T, rot_z, yaw_of
from robocal.relay.robot import QPC_HZ, HeadsetClock, RobotLink, TrajectoryRobot


def _T(x: float, yaw: float) -> np.ndarray:
    return make_T(rot_z(yaw), [x, 2.0 * x, 0.0])


def test_trajectory_robot_interpolates_translation_and_yaw():
    r = TrajectoryRobot(max_gap_s=0.5, max_age_s=0.05)
    assert isinstance(r, RobotLink)
    r.add(10.0, _T(0.0, 3.0))
    r.add(10.2, _T(0.1, -3.0))          # yaw wraps through pi: slerp takes the short way
    p = r.pose_at(10.05, 0.0)
    assert p is not None
    np.testing.assert_allclose(p.T_map_base[:3, 3], [0.025, 0.05, 0.0], atol=1e-12)
    short = 2 * np.pi - 6.0
    assert abs(((yaw_of(p.T_map_base[:3, :3]) - (3.0 + 0.25 * short)) + np.pi) % (2 * np.pi)
               - np.pi) < 1e-9
    assert p.age_s == pytest.approx(0.05)
    exact = r.pose_at(10.2, 0.0)
    assert exact is not None and exact.age_s == 0.0


def test_trajectory_robot_staleness():
    r = TrajectoryRobot(max_gap_s=0.3, max_age_s=0.05)
    assert r.pose_at(1.0, 0.0) is None            # no samples
    r.add(1.0, _T(0.0, 0.0))
    r.add(2.0, _T(1.0, 0.0))                      # a 1 s gap: too wide to interpolate
    assert r.pose_at(1.5, 0.0) is None
    assert r.pose_at(2.04, 0.0).age_s == pytest.approx(0.04)   # type: ignore[union-attr]
    assert r.pose_at(2.2, 0.0) is None            # past the last sample, too old
    assert r.pose_at(0.9, 0.0) is None


def test_trajectory_robot_waits_for_a_later_sample():
    r = TrajectoryRobot(max_gap_s=0.3, max_age_s=0.01)
    r.add(1.0, _T(0.0, 0.0))
    threading.Timer(0.1, lambda: r.add(1.2, _T(0.2, 0.0))).start()
    t0 = time.monotonic()
    p = r.pose_at(1.1, max_wait_s=1.0)
    assert p is not None and 0.05 < time.monotonic() - t0 < 0.9
    np.testing.assert_allclose(p.T_map_base[0, 3], 0.1, atol=1e-12)
    assert r.pose_at(1.5, max_wait_s=0.05) is None


def test_trajectory_robot_records_publications_and_joints():
    r = TrajectoryRobot()
    r.add_joints(1.0, {"j1": 0.5})
    assert r.joints_at(1.1) == {"j1": 0.5} and r.joints_at(5.0) is None
    r.publish_calibration(None, "searching", float("inf"), float("inf"))
    r.publish_calibration(np.eye(4), "converging", 0.1, 1.0)
    assert r.last_tf is None
    r.publish_calibration(np.eye(4), "locked", 0.01, 0.1)
    assert r.last_tf is not None and [p.tf for p in r.published] == [False, False, True]


def test_headset_clock():
    utc_offset = 133_000_000_000_000_000        # a FILETIME-sized offset
    clock = HeadsetClock(utc_offset_ticks=utc_offset, extra_offset_s=-3.0)
    qpc = 12_345 * QPC_HZ + 5
    t = clock.to_robot(qpc)
    assert t == pytest.approx((qpc + utc_offset) / QPC_HZ - 11_644_473_600 - 3.0)
    assert abs(clock.to_qpc(t) - qpc) <= 4
    assert clock.to_robot(qpc + QPC_HZ) - t == pytest.approx(1.0)


# -- the relay end to end: stand-in -> relay -> a real server, robot in memory ---------------

from robocal.relay.relay import Relay, RelayConfig, fused_T  # noqa: E402
from robocal.relay.standin import StandIn, render_scene  # noqa: E402
from robocal.relay.standin import calibration_error as _errors  # noqa: E402
from tests.test_server_helpers import LiveServer, live_server  # noqa: E402

TOKEN = "relay-token"
OFFSET_S = 4.0          # the headset's clock is 4 s behind the robot's


@pytest.fixture(scope="module")
def scene():
    return render_scene(seed=3, n_frames=30, speed_mps=0.5)


@pytest.fixture(scope="module")
def server():
    from robocal.server.settings import Settings

    with live_server(Settings(device="cpu", token=TOKEN)) as srv:
        yield srv


def _relay(scene, server, robot, standin: StandIn, **kw) -> Relay:
    cfg = RelayConfig(hl2ss_host="127.0.0.1", hl2ss_port=standin.port, rc_port=standin.rc_port,
                      server_url=server.ws, token=TOKEN, in_flight=1, max_wait_s=0.05,
                      backoff_initial_s=0.1, backoff_max_s=0.5, io_timeout_s=5.0, **kw)
    return Relay(cfg, robot)


def _run(scene, server, clock_offset_s: float, gaps=(), unlocated=frozenset()):
    robot = TrajectoryRobot(max_gap_s=0.2, max_age_s=0.1)
    scene.feed(robot, reports=False, margin_s=15.0, gaps=gaps)
    with StandIn(scene, rate_hz=25.0, clock_offset_s=OFFSET_S, unlocated=unlocated) as s:
        stats = _relay(scene, server, robot, s, clock_offset_s=clock_offset_s,
                       max_frames=len(scene.frames)).run()
    return stats, robot


def test_relay_end_to_end_clock_offset_corrected_vs_not(scene, server, capsys) -> None:
    stats, robot = _run(scene, server, clock_offset_s=OFFSET_S, unlocated=frozenset({5}))
    assert stats.frames_in == 30 and stats.unlocated == 1 and stats.frames_out == 29
    assert stats.stale == 0 and stats.errors == 0 and stats.results == 29
    T = fused_T(stats)
    err_t, err_r = _errors(T, scene.T_map_world)
    # Uncorrected: every robot pose looked up 4 s off (2 m along its path at 0.5 m/s).
    stats_u, robot_u = _run(scene, server, clock_offset_s=0.0)
    err_tu, err_ru = _errors(fused_T(stats_u), scene.T_map_world)
    with capsys.disabled():
        print(f"\nclock offset {OFFSET_S} s corrected: status {stats.last_status}, "
              f"{100 * err_t:.2f} cm {err_r:.3f} deg; uncorrected: status "
              f"{stats_u.last_status}, {100 * err_tu:.1f} cm {err_ru:.2f} deg")
    assert stats.last_status in ("converging", "locked")
    assert err_t < 0.02 and err_r < 0.5
    assert err_tu > 5 * max(err_t, 0.01)
    # What was published: the status always, a tf only when locked.
    assert robot.published and all(p.tf == (p.status == "locked") for p in robot.published)
    if stats.last_status == "locked":
        np.testing.assert_allclose(robot.last_tf, T)


def test_relay_stale_robot_poses_are_counted_not_calibrated(scene, server) -> None:
    t0 = scene.frames[0].t
    gap = (t0 + 1.0, t0 + 3.0)       # localisation lost for 2 s: frames 5 to 15
    stats, robot = _run(scene, server, clock_offset_s=OFFSET_S, gaps=(gap,))
    in_gap = [k for k, f in enumerate(scene.frames) if gap[0] + 0.2 < f.t < gap[1] - 0.2]
    assert stats.stale >= len(in_gap) and set(in_gap) <= set(stats.stale_seqs)
    assert stats.frames_out == 30
    # The server fused only frames that carried a robot pose.
    assert stats.last_fused is not None
    assert stats.last_fused["frames"] <= 30 - stats.stale
    _check_calibration_route(server, stats)


def _check_calibration_route(server, stats) -> None:  # noqa: ANN001
    """GET /v1/sessions/{id}/calibration: the session's last fused calibration (it ended)."""
    import httpx
    import msgpack

    url = f"{server.http}/v1/sessions/{stats.session}/calibration"
    auth = {"Authorization": f"Bearer {TOKEN}"}
    r = httpx.get(url, headers=auth)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == stats.last_fused["status"]
    assert body["frames"] == stats.last_fused["frames"]
    if body.get("T_map_world") is not None:
        np.testing.assert_allclose(body["T_map_world"], stats.last_fused["T_map_world"])
    r = httpx.get(url, headers={**auth, "Accept": "application/msgpack"})
    assert r.headers["content-type"].startswith("application/msgpack")
    assert msgpack.unpackb(r.content)["status"] == body["status"]
    assert httpx.get(url, params={"token": TOKEN}).status_code == 200
    r = httpx.get(url, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 401 and r.json()["code"] == "unauthorized"
    r = httpx.get(f"{server.http}/v1/sessions/nosuchsession/calibration", headers=auth)
    assert r.status_code == 404 and r.json()["code"] == "not_found"


class _PortServer(LiveServer):
    """A LiveServer on a given port: the same server URL after a restart."""

    def __init__(self, settings, port: int) -> None:  # noqa: ANN001
        import socket

        from robocal.server.serve import make_server

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", port))
        self.port = port
        self.settings = settings.model_copy(update={"host": "127.0.0.1", "port": port})
        self.server = make_server(self.settings)
        self.runtime = self.server.runtime
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       daemon=True)


def test_relay_survives_headset_and_server_going_away(scene, tmp_path) -> None:
    import socket

    from robocal.server.settings import Settings
    from tests.test_server_helpers import write_random_checkpoint

    settings = Settings(checkpoint=write_random_checkpoint(tmp_path / "tiny.pt"), device="cpu",
                        token=TOKEN, warmup=False)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    srv = _PortServer(settings, port).start()
    robot = TrajectoryRobot()
    scene.feed(robot, reports=False, margin_s=15.0)
    standin = StandIn(scene, rate_hz=10.0, clock_offset_s=OFFSET_S, loop=True).start()
    relay = _relay(scene, srv, robot, standin, clock_offset_s=OFFSET_S)
    relay.cfg.in_flight = 0
    th = threading.Thread(target=relay.run, daemon=True)
    th.start()

    def wait_out(n: int, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while relay.stats.frames_out < n and time.monotonic() < deadline:
            time.sleep(0.05)
        assert relay.stats.frames_out >= n, relay.stats.line()

    def wait_for(cond, timeout: float = 30.0) -> None:  # noqa: ANN001
        deadline = time.monotonic() + timeout
        while not cond() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert cond(), relay.stats.line()

    try:
        wait_out(3)
        standin.drop()                          # the stream breaks mid-way
        wait_for(lambda: relay.stats.headset_reconnects >= 1)
        wait_out(relay.stats.frames_out + 2)
        standin.pause()                         # the headset goes away ...
        time.sleep(1.0)
        standin.resume()                        # ... and comes back
        wait_for(lambda: relay.stats.headset_reconnects >= 2)
        wait_out(relay.stats.frames_out + 2)
        srv.stop()                              # the server goes away ...
        n, answered = relay.stats.frames_out, relay.stats.results
        assert answered >= 1
        time.sleep(1.0)
        srv = _PortServer(settings, port).start()   # ... and comes back, same URL
        wait_out(n + 3)
        assert relay.stats.server_reconnects >= 1
        deadline = time.monotonic() + 30
        while relay.stats.results <= answered and time.monotonic() < deadline:
            time.sleep(0.05)
        assert relay.stats.results > answered      # the new session answers
    finally:
        relay.stop()
        th.join(30)
        standin.stop()
        srv.stop()
    assert not th.is_alive()


def test_relay_command_line(scene, server) -> None:
    from typer.testing import CliRunner

    from robocal.cli import app

    with StandIn(scene, rate_hz=25.0) as s:
        r = CliRunner().invoke(app, ["relay", "--hl2ss", "127.0.0.1", "--hl2ss-port",
                                     str(s.port), "--rc-port", str(s.rc_port), "--url",
                                     server.ws, "--token", TOKEN, "--robot", "none",
                                     "--frames", "4"])
    assert r.exit_code == 0, r.output
    assert "in 4  out 4" in r.output and "session " in r.output
