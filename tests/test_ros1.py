"""Ros1Link against a real ROS 1 master: tf lookups, staleness, joint_states, the calibration back.

A ``roscore`` is started once per test process on a free port (ROS_MASTER_URI set for the
process and its children) and stopped at exit: rospy allows one node per process and binds it
to the master it started with, so every test here and in test_relay_ros_e2e.py shares it. The
robot is another process (``python -m robocal.relay.ros1 play``: its own node, as on a robot)
driving at 0.5 m/s. Locally the tests skip when ROS is not installed; under CI they fail.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from robocal.geometry.transforms import make_T, rot_x, rot_z
from robocal.relay import ros1
from robocal.relay.robot import RobotLink
from robocal.relay.ros1 import Ros1Link, T_from_xyz_quat, T_to_xyz_quat, Trajectory
from robocal.relay.standin import calibration_error as pose_error

SPEED = 0.5             # m/s
RADIUS = 2.0            # m: the robot drives an arc
JOINTS = [f"lbr_iiwa_joint_{i}" for i in range(1, 8)]
# rospy 1.15 (Debian) still calls Condition.notifyAll
pytestmark = pytest.mark.filterwarnings("ignore:notifyAll:DeprecationWarning")


def require_ros() -> None:
    """Skip (fail under CI) when ROS 1 or roscore is missing."""
    missing = []
    try:
        ros1.import_ros()
    except ros1.RosUnavailable as e:
        missing.append(str(e))
    if shutil.which("roscore") is None:
        missing.append("roscore (apt-get install ros-core)")
    if missing:
        msg = "ROS tests need " + "; ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(msg)    # CI installs ROS: missing there is a broken set-up, not a skip
        pytest.skip(msg)


class RosCore:
    """``roscore -p PORT`` in its own process group, with a throw-away ROS_HOME."""

    def __init__(self) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.uri = f"http://127.0.0.1:{self.port}"
        self.home = Path(tempfile.mkdtemp(prefix="robocal-roscore-"))
        os.environ.update(ROS_MASTER_URI=self.uri, ROS_HOSTNAME="127.0.0.1",
                          ROS_HOME=str(self.home), ROS_LOG_DIR=str(self.home / "log"))
        os.environ.pop("ROS_IP", None)
        self.log = open(self.home / "roscore.log", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(["roscore", "-p", str(self.port)], stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        import rosgraph

        deadline = time.monotonic() + 30
        while not rosgraph.is_master_online(self.uri):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"roscore did not start: {self.tail()}")
            time.sleep(0.1)

    def tail(self) -> str:
        with contextlib.suppress(OSError):
            return (self.home / "roscore.log").read_text(errors="replace")[-2000:]
        return ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self.log.close()
        shutil.rmtree(self.home, ignore_errors=True)


_CORE: RosCore | None = None


def ros_master() -> RosCore:
    """This process's roscore (started on first use, stopped at exit)."""
    global _CORE
    require_ros()
    if _CORE is None or _CORE.proc.poll() is not None:
        _CORE = RosCore()
        atexit.register(_CORE.stop)
    return _CORE


@pytest.fixture(scope="module")
def roscore() -> RosCore:
    return ros_master()


@contextlib.contextmanager
def player(traj_path: Path, *args: str, lead: float = 0.8
           ) -> Iterator[tuple[subprocess.Popen, float]]:
    """The robot: ``python -m robocal.relay.ros1 play`` in another process; yields it and the
    robot-clock time its trajectory starts (``lead`` seconds after its node is up)."""
    proc = subprocess.Popen([sys.executable, "-m", "robocal.relay.ros1", "play", str(traj_path),
                             "--lead", str(lead), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("playing t0="):
                t0 = float(line.split("=", 1)[1])
                break
        else:
            raise RuntimeError("the robot player did not start:\n" + "".join(lines[-30:]))
        yield proc, t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        proc.stdout.close()


# -- the robot's truth: an arc at 0.5 m/s -----------------------------------------------------


def arc_truth(s: float) -> np.ndarray:
    w = SPEED / RADIUS
    return make_T(rot_z(0.3 + w * s), [1.0 + RADIUS * np.sin(w * s),
                                       -2.0 + RADIUS * (1 - np.cos(w * s)), 0.0])


def joints_truth(s: float) -> np.ndarray:
    return np.array([0.1 * (j + 1) * s - 0.2 for j in range(len(JOINTS))])


def arc_trajectory(duration: float, hz: float = 200.0) -> Trajectory:
    t = np.arange(0.0, duration + 1e-9, 1.0 / hz)
    return Trajectory(t, np.stack([arc_truth(s) for s in t]), JOINTS,
                      np.stack([joints_truth(s) for s in t]))


def wait_for(pred, timeout: float) -> bool:  # noqa: ANN001
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


# -- conversions (no ROS needed) --------------------------------------------------------------


def test_row_major_T_to_quaternion_and_back():
    rng = np.random.default_rng(0)
    Rs = [np.eye(3), rot_z(np.pi), rot_x(np.pi), rot_z(np.pi) @ rot_x(np.pi / 2),
          rot_z(-np.pi / 2) @ rot_x(1e-9)]
    for _ in range(200):
        q = rng.normal(size=4)
        w, x, y, z = q / np.linalg.norm(q)
        Rs.append(T_from_xyz_quat([0, 0, 0], [x, y, z, w])[:3, :3])
    for R in Rs:
        T = make_T(R, rng.normal(size=3) * 10)
        xyz, q = T_to_xyz_quat(T)
        assert abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(T_from_xyz_quat(xyz, q), T, atol=1e-12)
    # ROS order is (x, y, z, w): a quarter turn about z
    _, q = T_to_xyz_quat(make_T(rot_z(np.pi / 2), [0, 0, 0]))
    np.testing.assert_allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_transform_msg_round_trip():
    require_ros()
    import rospy

    T = make_T(rot_z(2.5) @ rot_x(0.3), [1.5, -2.0, 0.25])
    msg = ros1.transform_msg(T, "map", "hololens_world", rospy.Time.from_sec(12.5))
    assert (msg.header.frame_id, msg.child_frame_id) == ("map", "hololens_world")
    assert msg.header.stamp.to_sec() == 12.5
    np.testing.assert_allclose(ros1.T_from_msg(msg), T, atol=1e-12)


def test_tf_stamps_chain_and_bracket():
    st = ros1.TfStamps(keep_s=10.0)
    st.add("map", "odom", 0.0, static=True)
    for t in (1.0, 1.1, 1.2, 2.0):
        st.add("/odom", "base_footprint", t, static=False)
    assert st.chain("map", "base_footprint") == ["base_footprint", "odom"]
    assert st.bracket("map", "base_footprint", 1.12) == pytest.approx((0.02, 0.1))
    assert st.bracket("map", "base_footprint", 1.5) == pytest.approx((0.3, 0.8))
    assert st.bracket("map", "base_footprint", 1.1) == (0.0, 0.0)
    assert st.bracket("map", "base_footprint", 2.5) is None       # nothing after
    assert st.bracket("map", "nowhere", 1.1) is None


# -- against roscore --------------------------------------------------------------------------


@pytest.fixture
def link(roscore: RosCore) -> Iterator[Ros1Link]:
    lk = Ros1Link(max_gap_s=0.2, max_age_s=0.1)
    yield lk
    lk.close()


def test_pose_at_interpolates_waits_and_says_stale(link: Ros1Link, tmp_path: Path):
    assert isinstance(link, RobotLink)
    traj = arc_trajectory(3.0).save(tmp_path / "arc.npz")
    with player(traj, "--rate", "50", "--odom-rate", "20", "--gap", "1.2", "2.0",
                "--odom-offset", "0.4", "-0.3", "0.2", "--hold", "0") as (proc, t0):
        # bounded wait: asked for a time whose samples have not come yet, it waits for them
        t_future = t0 + 0.3
        assert time.time() < t_future - 0.1
        p = link.pose_at(t_future, max_wait_s=1.5)
        assert p is not None
        assert time.time() >= t_future
        assert pose_error(p.T_map_base, arc_truth(0.3))[0] < 1e-3
        # tf2's interpolation between 50 Hz samples (through map -> odom at 20 Hz): 1 mm
        rng = np.random.default_rng(1)
        errs, ages = [], []
        for s in np.sort(rng.uniform(0.05, 1.1, 40)):
            p = link.pose_at(t0 + s, max_wait_s=1.0)
            assert p is not None, s
            assert p.stamp == t0 + s
            errs.append(pose_error(p.T_map_base, arc_truth(s)))
            ages.append(p.age_s)
        errs = np.array(errs)
        assert errs[:, 0].max() < 1e-3, errs[:, 0].max()
        assert errs[:, 1].max() < 0.01, errs[:, 1].max()
        # the worst link's nearest sample: half of map->odom's 1/20 s, unless the player ran
        # late (a loaded machine); never beyond the link's max_age_s
        assert min(ages) >= 0.0 and max(ages) <= link.max_age_s
        assert np.median(ages) <= 0.5 / 20 + 2e-3
        assert wait_for(lambda: time.time() > t0 + 2.3, 15)
        # no samples near: a 0.8 s hole in the robot's tf -> stale, not a wrong pose
        stale0 = link.stats.stale
        t_start = time.monotonic()
        assert link.pose_at(t0 + 1.6, max_wait_s=0.3) is None
        assert link.pose_at(t0 + 1.25, max_wait_s=0.3) is None   # nearest 0.05 s, gap 0.8 s
        assert link.pose_at(t0 - 5.0, max_wait_s=0.3) is None    # before the first sample
        t_future = time.time() + 30.0                             # after the last one
        assert link.pose_at(t_future, max_wait_s=0.3) is None
        assert link.pose_at(0.0, max_wait_s=0.3) is None          # not "the latest"
        elapsed = time.monotonic() - t_start
        assert elapsed < 4 * 0.3 + 0.8, elapsed                    # each wait bounded
        assert link.stats.stale == stale0 + 5
        assert link.pose_at(t0 + 2.1, max_wait_s=0.5) is not None  # samples again after
        # joint_states: per joint, the latest message at or before t (50 Hz)
        j = link.joints_at(t0 + 0.8)
        assert j is not None and sorted(j) == sorted(JOINTS)
        truth = dict(zip(JOINTS, joints_truth(0.8), strict=True))
        for n in JOINTS:
            assert truth[n] - 0.7 * 0.03 <= j[n] <= truth[n] + 1e-9, (n, j[n], truth[n])
        assert link.joints_at(t0 - 5.0) is None
        assert link.joints_at(t0 + 1.8) is None              # nothing for 0.6 s > 0.5 s


def _listen(topic_type, topic: str):  # noqa: ANN001, ANN202
    import rospy

    got: list = []
    lock = threading.Lock()

    def cb(msg) -> None:  # noqa: ANN001
        with lock:
            got.append(msg)
    return rospy.Subscriber(topic, topic_type, cb, queue_size=100), got


def test_publish_calibration_tf_only_when_locked_status_always(link: Ros1Link):
    import rospy
    import tf2_ros
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    buf = tf2_ros.Buffer(debug=False)
    listener = tf2_ros.TransformListener(buf)
    sub, diags = _listen(DiagnosticArray, "/diagnostics")
    try:
        assert wait_for(lambda: sub.get_num_connections() > 0, 15)
        T = make_T(rot_z(1.2) @ rot_x(np.pi / 2), [3.25, -1.5, 0.8])

        def ours(level: int | None = None) -> list:
            return [s for m in list(diags) for s in m.status if s.name == ros1.STATUS_NAME
                    and (level is None or s.level == level)]

        link.publish_calibration(None, "searching", float("inf"), float("inf"))
        link.publish_calibration(T, "converging", 0.05, 2.0)
        assert wait_for(lambda: any(s.message == "converging" for s in ours()), 15)
        time.sleep(0.5)
        assert not buf.can_transform("map", "hololens_world", rospy.Time(0))
        assert all(s.level == DiagnosticStatus.WARN for s in ours())

        link.publish_calibration(T, "locked", 0.004, 0.1)
        tf = buf.lookup_transform("map", "hololens_world", rospy.Time(0), rospy.Duration(5))
        np.testing.assert_allclose(ros1.T_from_msg(tf), T, atol=1e-6)
        assert tf.header.stamp.to_sec() > time.time()     # future-dated, as AMCL's map->odom
        # re-sent while locked: a lookup at "now" works a second later
        time.sleep(1.0)
        now = rospy.Time.now()
        tf = buf.lookup_transform("map", "hololens_world", now, rospy.Duration(1))
        np.testing.assert_allclose(ros1.T_from_msg(tf), T, atol=1e-6)
        assert wait_for(lambda: ours(DiagnosticStatus.OK), 15)
        ok = ours(DiagnosticStatus.OK)[-1]
        values = {kv.key: kv.value for kv in ok.values}
        assert values["status"] == "locked" and values["tf_published"] == "true"
        assert float(values["sigma_t_m"]) == pytest.approx(0.004)
        assert float(values["sigma_yaw_deg"]) == pytest.approx(0.1)
        assert (values["parent_frame"], values["child_frame"]) == ("map", "hololens_world")

        # the lock lost: the tf is no longer re-sent and goes stale
        link.publish_calibration(T, "converging", 0.05, 2.0)
        time.sleep(0.4)
        sent = link.stats.tf_sent
        last = buf.lookup_transform("map", "hololens_world", rospy.Time(0)).header.stamp
        time.sleep(0.6)
        assert buf.lookup_transform("map", "hololens_world", rospy.Time(0)).header.stamp == last
        assert not buf.can_transform("map", "hololens_world", rospy.Time.now())
        link.close()
        assert wait_for(lambda: ours(DiagnosticStatus.STALE), 15)
        link.publish_calibration(T, "locked", 0.004, 0.1)         # after close: ignored
        assert link.stats.tf_sent == sent
    finally:
        sub.unregister()
        listener.unregister()


def test_no_master_is_a_usage_error():
    require_ros()
    t = time.monotonic()
    with pytest.raises(ros1.RosUnavailable, match="no ROS master"):
        ros1.wait_for_master("http://127.0.0.1:9", wait_s=0.3)
    assert time.monotonic() - t < 3


def test_close_delivers_its_stale_status_even_right_after_a_publish(roscore: RosCore):
    """close() publishes STALE and unregisters at once. rospy's queued publisher writes from
    a thread per subscriber and would drop what it has not written once its connection is
    closed; a subscriber must still get STALE as each link's last word, right after a burst
    of statuses (the race an earlier session feared; not seen here in 8 links of 30)."""
    import rospy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    topic = "/diagnostics_close_test"
    sub, diags = _listen(DiagnosticArray, topic)
    try:
        for k in range(8):
            world = f"hololens_world_{k}"
            lk = Ros1Link(diagnostics_topic=topic, world_frame=world, republish_hz=0.0)
            assert wait_for(lambda lk=lk: lk._diag.get_num_connections() > 0, 15)
            for _ in range(30):  # a burst: the queue holds some when close() comes
                lk.publish_calibration(np.eye(4), "locked", 0.004, 0.1)
            lk.close()

            def last(world: str = world) -> DiagnosticStatus | None:
                ours = [s for m in list(diags) for s in m.status if s.hardware_id == world]
                return ours[-1] if ours else None
            assert wait_for(lambda: last() is not None and last().level
                            == DiagnosticStatus.STALE, 5), (k, last())
    finally:
        sub.unregister()
    assert not rospy.is_shutdown()
