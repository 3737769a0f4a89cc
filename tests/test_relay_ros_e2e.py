"""End to end with ROS 1: HoloLens stand-in (hl2ss wire format) -> relay -> a real server with
the shipped weights -> Ros1Link -> tf on a real roscore, read back by a tf2 listener.

The robot is another process (``python -m robocal.relay.ros1 play``) publishing the stand-in's
truth trajectory (0.5 m/s) as tf ``map`` -> ``odom`` -> ``base_footprint`` on the robot's clock
(ROS time), with a 1 s hole in it. The headset's clock is OFFSET_S behind the robot's.

Three runs over the same 30 frames:
1. relay, offset corrected, served in real time (the relay's lookups wait for the tf);
2. relay, offset left uncorrected (its lookups land OFFSET_S early, 2 m along the path);
3. the same frames streamed straight to the server with the truth's T_map_base, the frames
   the relay found stale sent without one: what the relay and ROS should reproduce.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from robocal.geometry.transforms import T_from_list, T_to_list
from robocal.relay.standin import calibration_error as _err
from tests.test_ros1 import RosCore, player, ros_master

pytestmark = [pytest.mark.slow,
              pytest.mark.filterwarnings("ignore:notifyAll:DeprecationWarning")]

OFFSET_S = 4.0          # the headset's UTC is 4 s behind the robot's clock
LEAD_S = 1.0            # trajectory starts this long before (first frame - OFFSET_S)
GAP = (12, 16)          # the robot's tf is lost around frames 12..16 (scenario 5 Hz)
WORLD = "hololens_world"


@pytest.fixture(scope="module")
def core() -> RosCore:
    from robocal.relay import ros1

    c = ros_master()
    ros1.init_node()            # this process's node: the relay's link and the test's listener
    return c


@pytest.fixture(scope="module")
def scene(core: RosCore):  # noqa: ANN201
    from robocal.relay.standin import render_scene

    return render_scene(seed=3, n_frames=30, speed_mps=0.5)


@pytest.fixture(scope="module")
def server(core: RosCore) -> Iterator:
    from robocal.server.settings import Settings
    from tests.test_server_helpers import live_server

    with live_server(Settings(device="cpu")) as srv:
        yield srv


@contextlib.contextmanager
def robot(scene, tmp_path: Path) -> Iterator[float]:  # noqa: ANN001
    """Play the scene's truth on ROS; sets scene.robot_epoch_s to match; yields t0."""
    from robocal.relay.ros1 import Trajectory

    t_first, t_last = scene.frames[0].t, scene.frames[-1].t
    s_a = t_first - OFFSET_S - LEAD_S
    s = np.arange(s_a, t_last + 1.0, 0.01)
    traj = Trajectory(s - s_a, np.stack([scene.scenario.robot.pose(float(x)) for x in s]))
    path = traj.save(tmp_path / "truth.npz")
    k0, k1 = GAP
    gap = (scene.frames[k0].t - 0.1 - s_a, scene.frames[k1].t + 0.1 - s_a)
    with player(path, "--rate", "50", "--odom-rate", "20", "--gap", str(gap[0]), str(gap[1]),
                "--odom-offset", "0.7", "-0.4", "0.3", "--hold", "120", lead=0.5) as (_, t0):
        scene.robot_epoch_s = t0 - s_a      # robot time of scenario time s: s + epoch
        yield t0


def _relay_run(scene, server, link, offset_s: float, rate_hz: float):  # noqa: ANN001, ANN202
    from robocal.relay.relay import Relay, RelayConfig
    from robocal.relay.standin import StandIn

    with StandIn(scene, rate_hz=rate_hz, clock_offset_s=OFFSET_S) as s:
        cfg = RelayConfig(hl2ss_host="127.0.0.1", hl2ss_port=s.port, rc_port=s.rc_port,
                          server_url=server.ws, in_flight=1, max_wait_s=0.3,
                          backoff_initial_s=0.1, backoff_max_s=0.5, io_timeout_s=5.0,
                          clock_offset_s=offset_s, max_frames=len(scene.frames))
        return Relay(cfg, link).run()


def _read_tf(buf, after: float) -> np.ndarray | None:  # noqa: ANN001
    """map -> hololens_world from the test's own tf2 listener, stamped after ``after``."""
    import rospy

    from robocal.relay.ros1 import T_from_msg

    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        with contextlib.suppress(Exception):
            tf = buf.lookup_transform("map", WORLD, rospy.Time(0))
            if tf.header.stamp.to_sec() > after:
                return T_from_msg(tf)
        time.sleep(0.05)
    return None


def _direct(scene, server, stale: set[int]) -> dict:  # noqa: ANN001
    """The same frames straight to the server (no relay, no ROS), truth as T_map_base."""
    from websockets.sync.client import connect

    from robocal.client_sim import wire
    from robocal.relay.standin import StandIn
    from robocal.wire.codecs import encode_array
    from robocal.wire.protocol import Array, Frame, Result

    sensor = StandIn(scene).calibration().sensor()
    fused = None
    with connect(server.ws, max_size=2**26, open_timeout=10) as ws:
        ws.send(wire.pack(wire.hello(sensor, (0.0, 1.0, 0.0), "direct")))
        wire.parse(ws.recv(timeout=10))
        for k, f in enumerate(scene.frames):
            ws.send(wire.pack(Frame(
                seq=k, t=scene.t_robot(k), depth=Array(**encode_array(f.depth, "rvl")),
                T_world_camera=T_to_list(f.T_world_camera),
                T_map_base=None if k in stale else T_to_list(f.T_map_base))))
            msg = wire.parse(ws.recv(timeout=60))
            assert isinstance(msg, Result)
            if msg.calibration is not None and msg.calibration.fused is not None:
                fused = msg.calibration.fused.model_dump()
        ws.send(wire.bye())
    return fused


def test_relay_to_ros_tf_end_to_end(core, scene, server, tmp_path, capsys) -> None:  # noqa: ANN001
    import tf2_ros

    from robocal.relay.ros1 import Ros1Link

    t_start = time.monotonic()
    buf = tf2_ros.Buffer(debug=False)
    listener = tf2_ros.TransformListener(buf)
    truth = scene.T_map_world
    # one link for both runs, as one relay process would have: its tf buffer fills from the
    # start of the robot's trajectory, and a new server session (searching) stops the tf
    link = Ros1Link(world_frame=WORLD, max_gap_s=0.2, max_age_s=0.1)
    try:
        with robot(scene, tmp_path):
            # 1. corrected, in real time: wait until frame 0's robot time has passed
            while time.time() < scene.t_robot(0) + 0.3:
                time.sleep(0.05)
            t1 = time.time()
            stats = _relay_run(scene, server, link, OFFSET_S, rate_hz=5.0)
            T_ros = _read_tf(buf, t1)
            tf_sent_1 = link.stats.tf_sent
            # 2. uncorrected: same frames (historic robot times, in the tf cache)
            t2 = time.time()
            stats_u = _relay_run(scene, server, link, 0.0, rate_hz=25.0)
            T_ros_u = _read_tf(buf, t2) if stats_u.last_status == "locked" else None
    finally:
        link.close()
        listener.unregister()
    # 3. the same frames streamed directly
    direct = _direct(scene, server, set(stats.stale_seqs))
    T_direct = T_from_list(direct["T_map_world"])
    T_relay = T_from_list(stats.last_fused["T_map_world"])
    T_u = T_ros_u if T_ros_u is not None else \
        (T_from_list(stats_u.last_fused["T_map_world"])
         if stats_u.last_fused and stats_u.last_fused.get("T_map_world") else None)

    e_truth, e_direct, e_u = _err(T_ros, truth), _err(T_ros, T_direct), _err(T_u, truth)
    e_direct_truth = _err(T_direct, truth)
    in_gap = list(range(GAP[0], GAP[1] + 1))
    with capsys.disabled():
        print(f"\nROS e2e ({time.monotonic() - t_start:.0f} s): corrected {stats.last_status} "
              f"{stats.last_fused['frames']} frames, tf vs truth {100 * e_truth[0]:.2f} cm "
              f"{e_truth[1]:.3f} deg, vs direct {100 * e_direct[0]:.3f} cm {e_direct[1]:.4f} "
              f"deg (direct vs truth {100 * e_direct_truth[0]:.2f} cm "
              f"{e_direct_truth[1]:.3f} deg); stale {stats.stale} {stats.stale_seqs}; "
              f"uncorrected {stats_u.last_status} {100 * e_u[0]:.1f} cm {e_u[1]:.2f} deg, "
              f"stale {stats_u.stale}")

    # what the relay saw
    assert stats.frames_in == stats.frames_out == 30 and stats.errors == 0
    assert stats.results == 30
    assert set(in_gap) <= set(stats.stale_seqs)                 # counted ...
    assert stats.stale <= len(in_gap) + 1
    assert stats.last_fused["frames"] <= 30 - stats.stale       # ... not calibrated
    assert stats.last_status == "locked"
    # the tf read back from ROS: the relay's fused value, near the truth and the direct run
    assert T_ros is not None
    np.testing.assert_allclose(T_ros, T_relay, atol=1e-6)
    assert e_truth[0] < 0.02 and e_truth[1] < 0.5, e_truth
    assert e_direct[0] < 0.005 and e_direct[1] < 0.1, e_direct
    assert direct["frames"] == stats.last_fused["frames"]
    assert tf_sent_1 > 0
    # uncorrected: calibrated (robot poses found, 4 s off) and measurably worse
    assert stats_u.stale <= len(in_gap) + 2 and np.isfinite(e_u[0])
    assert e_u[0] > 10 * max(e_truth[0], 0.01), e_u
