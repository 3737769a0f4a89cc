"""ROS 1 (rospy) implementation of the relay's RobotLink, and a tf player for a simulated robot.

:class:`Ros1Link` is one rospy node (anonymous name, ``disable_signals=True`` so that it lives
inside the relay's process and leaves SIGINT to it):

- ``pose_at(t)``: the tf from ``map_frame`` to ``base_frame`` (``map`` -> ``base_footprint``)
  at ``rospy.Time(t)``, looked up in a tf2 buffer fed by a tf2 listener, with tf2's own
  interpolation between samples and tf2's bounded wait (``lookup_transform(..., timeout)``) for
  a sample after ``t``. tf2 interpolates across any gap and refuses only to extrapolate, so the
  listener also keeps the stamps of every dynamic link: the pose is stale (``None``) when, on
  any link of the chain, the samples around ``t`` are more than ``max_gap_s`` apart or the
  nearest is more than ``max_age_s`` away, and when the lookup fails (unknown frame, no path,
  extrapolation after the wait). ``RobotPose.age_s`` is the worst link's distance from ``t`` to
  its nearest sample.
- ``joints_at(t)``: ``sensor_msgs/JointState`` on ``joint_states``: per joint, the latest
  position stamped at or before ``t`` and at most ``joints_max_age_s`` old (several publishers,
  each with its own joints, merge).
- ``publish_calibration(...)``: ``map_frame`` -> ``world_frame`` (``hololens_world``) on the
  dynamic ``/tf`` only while ``status == "locked"``, re-sent at ``republish_hz`` and stamped
  ``future_date_s`` ahead (as AMCL stamps ``map`` -> ``odom``), so that lookups at "now"
  succeed between sends; when the lock is lost the re-sending stops and the tf goes stale
  within a fraction of a second, which is the signal a consumer can see. ``/tf_static`` would
  be wrong here: it is latched for ever, cannot be withdrawn, and a refined value would
  replace the old one without a time stamp to tell them apart. The status always goes to
  ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``, re-sent at 1 Hz): level OK when
  locked, WARN while searching or converging, STALE once closed.

rospy allows one node per process: the first ``Ros1Link`` starts it, later ones share it, and
``close()`` drops a link's subscriptions and publishers but leaves the node (a process cannot
start a second one after a shutdown).

ROS comes from Debian (``apt-get install ros-core python3-rospy python3-tf2-ros ...``, see
docs/ros.md) or from a sourced ROS install. The Debian packages live in
``/usr/lib/python3/dist-packages``, which a virtual environment does not see: :func:`import_ros`
appends that directory to ``sys.path`` when ROS is asked for and ``rospy`` is not importable as
is (appended, so the environment's own packages still win).

``python -m robocal.relay.ros1 play TRAJ.npz --t0 T`` publishes a simulated robot: tf
``map`` -> ``odom`` -> ``base_footprint`` and ``joint_states`` from a recorded trajectory, on the
robot's clock (tests, demos without a robot).
"""

from __future__ import annotations

import argparse
import bisect
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robocal.errors import UsageError
from robocal.geometry.transforms import inv_T, make_T, rot_z
from robocal.relay.robot import R_from_quat, RobotPose, interpolate_T, quat_from_R

#: Where ROS 1's Python packages are when they are not on the path: Debian's packages, then a
#: ROS Noetic install (``/opt/ros``) that was not sourced.
ROS_PYTHON_DIRS = ("/usr/lib/python3/dist-packages", "/opt/ros/noetic/lib/python3/dist-packages")
ROS_APT = ("ros-core python3-rospy python3-tf2-ros python3-tf2-msgs python3-geometry-msgs "
           "python3-sensor-msgs python3-diagnostic-msgs")
DEFAULT_MASTER = "http://localhost:11311"
STATUS_NAME = "robocal: calibration"


class RosUnavailable(UsageError):
    """ROS 1 is not installed, or no master answers."""


def import_ros() -> Any:
    """Import rospy (and check tf2_ros and the messages); the ``rospy`` module.

    Appends the ROS package directories to ``sys.path`` only when needed.
    """
    try:
        import rospy  # noqa: F401
    except ImportError:
        for d in ROS_PYTHON_DIRS:
            if Path(d, "rospy").is_dir() and d not in sys.path:
                sys.path.append(d)
    try:
        import diagnostic_msgs.msg  # noqa: F401
        import geometry_msgs.msg  # noqa: F401
        import rospy
        import sensor_msgs.msg  # noqa: F401
        import tf2_msgs.msg  # noqa: F401
        import tf2_ros  # noqa: F401
    except ImportError as e:
        raise RosUnavailable(f"ROS 1 is not available ({e}); on Debian: apt-get install "
                             f"{ROS_APT}") from e
    return rospy


def master_uri() -> str:
    return os.environ.get("ROS_MASTER_URI", DEFAULT_MASTER)


def wait_for_master(uri: str, wait_s: float = 5.0) -> None:
    """Return once the ROS master at ``uri`` answers; RosUnavailable after ``wait_s``."""
    import_ros()
    import rosgraph

    deadline = time.monotonic() + wait_s
    while not rosgraph.is_master_online(uri):
        if time.monotonic() > deadline:
            raise RosUnavailable(f"no ROS master answers at {uri} (is roscore running? "
                                 "ROS_MASTER_URI)")
        time.sleep(0.1)


def init_node(name: str = "robocal_relay", master: str | None = None,
              wait_s: float = 5.0) -> str:
    """Start this process's rospy node (once; later calls return its name).

    Checks that the master answers first: rospy's own start blocks until it does.
    """
    rospy = import_ros()
    if rospy.core.is_initialized():
        return rospy.get_name()
    uri = master or master_uri()
    wait_for_master(uri, wait_s)
    argv = [sys.argv[0] if sys.argv else "robocal", f"__master:={uri}"]
    rospy.init_node(name, argv=argv, anonymous=True, disable_signals=True)
    return rospy.get_name()


# --- conversions ---------------------------------------------------------------------------


def T_to_xyz_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A row-major 4x4 (ROBOT.md) as translation (3) and ROS quaternion (x, y, z, w)."""
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    w, x, y, z = quat_from_R(T[:3, :3])
    return T[:3, 3].copy(), np.array([x, y, z, w])


def T_from_xyz_quat(xyz: Any, quat_xyzw: Any) -> np.ndarray:
    x, y, z, w = (float(v) for v in quat_xyzw)
    return make_T(R_from_quat(np.array([w, x, y, z])), [float(v) for v in xyz])


def transform_msg(T: np.ndarray, parent: str, child: str, stamp: Any) -> Any:
    """geometry_msgs/TransformStamped: ``child`` in ``parent`` (T = T_parent_child)."""
    from geometry_msgs.msg import TransformStamped

    xyz, q = T_to_xyz_quat(T)
    msg = TransformStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = parent
    msg.child_frame_id = child
    tr, rot = msg.transform.translation, msg.transform.rotation
    tr.x, tr.y, tr.z = (float(v) for v in xyz)
    rot.x, rot.y, rot.z, rot.w = (float(v) for v in q)
    return msg


def T_from_msg(transform: Any) -> np.ndarray:
    """A geometry_msgs/Transform (or TransformStamped) as a 4x4."""
    tf = getattr(transform, "transform", transform)
    tr, q = tf.translation, tf.rotation
    return T_from_xyz_quat((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w))


# --- the stamps of the tf tree ---------------------------------------------------------------


class TfStamps:
    """Which frame hangs from which, and the stamps each dynamic link was sampled at.

    tf2 does not say how far apart the samples it interpolated between were; this does.
    """

    def __init__(self, keep_s: float) -> None:
        self.keep_s = keep_s
        self._lock = threading.Lock()
        self._parent: dict[str, str] = {}
        self._static: set[str] = set()
        self._stamps: dict[str, list[float]] = {}

    def add(self, parent: str, child: str, stamp: float, static: bool) -> None:
        parent, child = parent.lstrip("/"), child.lstrip("/")
        with self._lock:
            self._parent[child] = parent
            if static:
                self._static.add(child)
                self._stamps.pop(child, None)
                return
            self._static.discard(child)
            st = self._stamps.setdefault(child, [])
            if not st or stamp > st[-1]:
                st.append(stamp)
            else:
                i = bisect.bisect_left(st, stamp)
                if i == len(st) or st[i] != stamp:
                    st.insert(i, stamp)
            cut = bisect.bisect_left(st, st[-1] - self.keep_s)
            if cut:
                del st[:cut]

    def clear(self) -> None:
        with self._lock:
            self._parent.clear()
            self._static.clear()
            self._stamps.clear()

    def _to_root(self, frame: str) -> list[str]:
        path = [frame]
        while path[-1] in self._parent and len(path) < 64:
            path.append(self._parent[path[-1]])
        return path

    def chain(self, a: str, b: str) -> list[str] | None:
        """The child frames of the links between a and b (None when not connected)."""
        with self._lock:
            pa, pb = self._to_root(a.lstrip("/")), self._to_root(b.lstrip("/"))
        if pa[-1] != pb[-1]:
            return None
        while len(pa) > 1 and len(pb) > 1 and pa[-2] == pb[-2]:
            pa.pop()
            pb.pop()
        return pa[:-1] + pb[:-1]

    def bracket(self, a: str, b: str, t: float) -> tuple[float, float] | None:
        """(age, gap) at t over the chain's dynamic links: the worst link's distance from t to
        its nearest sample, and the widest span between the samples around t. None when a
        link has no sample on one side of t (or the frames are not connected)."""
        links = self.chain(a, b)
        if links is None:
            return None
        age = gap = 0.0
        with self._lock:
            for child in links:
                if child in self._static:
                    continue
                st = self._stamps.get(child)
                if not st:
                    return None
                i = bisect.bisect_left(st, t)
                if i < len(st) and st[i] == t:
                    continue
                if i == 0 or i == len(st):
                    return None
                t0, t1 = st[i - 1], st[i]
                age = max(age, min(t - t0, t1 - t))
                gap = max(gap, t1 - t0)
        return age, gap


# --- the link --------------------------------------------------------------------------------


@dataclass
class LinkStats:
    poses: int = 0              # pose_at answered with a pose
    stale: int = 0              # pose_at answered None
    joints: int = 0
    tf_sent: int = 0
    diagnostics_sent: int = 0


@dataclass
class _Calibration:
    T_map_world: np.ndarray | None
    status: str
    sigma_t_m: float
    sigma_yaw_deg: float


@dataclass
class Ros1Link:
    """RobotLink over ROS 1 (see the module's docstring). Frame names and topics are ROS
    names; ``max_gap_s`` / ``max_age_s`` bound the tf samples a pose may come from."""

    map_frame: str = "map"
    base_frame: str = "base_footprint"
    world_frame: str = "hololens_world"
    joint_states_topic: str = "joint_states"
    diagnostics_topic: str = "/diagnostics"
    max_gap_s: float = 0.5
    max_age_s: float = 0.25
    joints_max_age_s: float = 0.5
    cache_s: float = 30.0
    republish_hz: float = 10.0
    future_date_s: float = 0.1
    node_name: str = "robocal_relay"
    master: str | None = None
    stats: LinkStats = field(default_factory=LinkStats)

    def __post_init__(self) -> None:
        rospy = import_ros()
        import tf2_ros
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState

        self._rospy = rospy
        self._tf2 = tf2_ros
        init_node(self.node_name, self.master)
        self.stamps = TfStamps(self.cache_s)
        self.buffer = tf2_ros.Buffer(cache_time=rospy.Duration.from_sec(self.cache_s),
                                     debug=False)
        self.listener = _listener_class()(self.buffer, self.stamps)
        self._joints: deque[tuple[float, list[str], list[float]]] = deque(maxlen=4096)
        self._joints_lock = threading.Lock()
        self._joint_sub = rospy.Subscriber(self.joint_states_topic, JointState, self._on_joints,
                                           queue_size=100)
        self._broadcaster = tf2_ros.TransformBroadcaster()
        self._diag = rospy.Publisher(self.diagnostics_topic, DiagnosticArray, queue_size=10)
        self._cal: _Calibration | None = None
        self._cal_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._republish, name="ros1-republish",
                                        daemon=True)
        self._thread.start()

    # -- the robot's pose -----------------------------------------------------------------

    def pose_at(self, t_robot: float, max_wait_s: float = 0.0) -> RobotPose | None:
        rospy, tf2 = self._rospy, self._tf2
        if not t_robot > 0:                 # rospy.Time(0) would mean "the latest"
            self.stats.stale += 1
            return None
        try:
            tf = self.buffer.lookup_transform(self.map_frame, self.base_frame,
                                              rospy.Time.from_sec(t_robot),
                                              rospy.Duration.from_sec(max(0.0, max_wait_s)))
        except (tf2.TransformException, rospy.ROSInterruptException):
            self.stats.stale += 1
            return None
        around = self.stamps.bracket(self.map_frame, self.base_frame, t_robot)
        if around is None or around[0] > self.max_age_s or around[1] > self.max_gap_s:
            self.stats.stale += 1
            return None
        self.stats.poses += 1
        return RobotPose(T_from_msg(tf), float(t_robot), around[0])

    # -- joints ---------------------------------------------------------------------------

    def _on_joints(self, msg: Any) -> None:
        stamp = msg.header.stamp.to_sec() or self._rospy.get_time()
        item = (stamp, list(msg.name), list(msg.position))
        with self._joints_lock:
            if self._joints and stamp < self._joints[-1][0]:
                items = sorted([*self._joints, item], key=lambda s: s[0])
                self._joints.clear()
                self._joints.extend(items)
            else:
                self._joints.append(item)

    def joints_at(self, t_robot: float) -> dict[str, float] | None:
        out: dict[str, float] = {}
        with self._joints_lock:
            for stamp, names, positions in reversed(self._joints):
                if stamp > t_robot:
                    continue
                if t_robot - stamp > self.joints_max_age_s:
                    break
                for n, p in zip(names, positions, strict=False):
                    out.setdefault(n, float(p))
        if not out:
            return None
        self.stats.joints += 1
        return out

    # -- the calibration back -------------------------------------------------------------

    def publish_calibration(self, T_map_world: np.ndarray | None, status: str,
                            sigma_t_m: float, sigma_yaw_deg: float) -> None:
        if self._stop.is_set():             # closed: an answer that came in late
            return
        T = None if T_map_world is None else np.asarray(T_map_world, np.float64).reshape(4, 4)
        cal = _Calibration(T, str(status), float(sigma_t_m), float(sigma_yaw_deg))
        with self._cal_lock:
            self._cal = cal
        self._send_tf(cal)
        self._send_diagnostics(cal)

    def _locked(self, cal: _Calibration | None) -> bool:
        return cal is not None and cal.status == "locked" and cal.T_map_world is not None

    def _send_tf(self, cal: _Calibration | None) -> None:
        if not self._locked(cal) or self._stop.is_set():
            return
        rospy = self._rospy
        stamp = rospy.Time.now() + rospy.Duration.from_sec(self.future_date_s)
        self._broadcaster.sendTransform(transform_msg(cal.T_map_world, self.map_frame,
                                                      self.world_frame, stamp))
        self.stats.tf_sent += 1

    def _send_diagnostics(self, cal: _Calibration | None, closed: bool = False) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        st = DiagnosticStatus()
        st.name = STATUS_NAME
        st.hardware_id = self.world_frame
        status = "closed" if closed else cal.status if cal else "searching"
        st.level = (DiagnosticStatus.STALE if closed else
                    DiagnosticStatus.OK if self._locked(cal) else DiagnosticStatus.WARN)
        st.message = status
        values = {"status": status, "tf_published": str(self._locked(cal) and not closed).lower(),
                  "parent_frame": self.map_frame, "child_frame": self.world_frame,
                  "sigma_t_m": f"{cal.sigma_t_m:.6g}" if cal else "nan",
                  "sigma_yaw_deg": f"{cal.sigma_yaw_deg:.6g}" if cal else "nan",
                  "poses": str(self.stats.poses), "stale_poses": str(self.stats.stale)}
        if cal is not None and cal.T_map_world is not None:
            xyz, q = T_to_xyz_quat(cal.T_map_world)
            values["translation_xyz"] = " ".join(f"{v:.6f}" for v in xyz)
            values["rotation_xyzw"] = " ".join(f"{v:.9f}" for v in q)
        st.values = [KeyValue(k, v) for k, v in values.items()]
        msg = DiagnosticArray()
        msg.header.stamp = self._rospy.Time.now()
        msg.status = [st]
        self._diag.publish(msg)
        self.stats.diagnostics_sent += 1

    def _republish(self) -> None:
        period = 1.0 / self.republish_hz if self.republish_hz > 0 else 1.0
        next_diag = time.monotonic() + 1.0
        while not self._stop.wait(period):
            with self._cal_lock:
                cal = self._cal
            try:
                if self.republish_hz > 0:
                    self._send_tf(cal)
                if time.monotonic() >= next_diag:
                    next_diag = time.monotonic() + 1.0
                    self._send_diagnostics(cal)
            except self._rospy.ROSException:
                return                      # rospy shut down under us

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(2.0)
        try:
            with self._cal_lock:
                cal = self._cal
            self._send_diagnostics(cal, closed=True)
        except self._rospy.ROSException:
            pass
        self.listener.unregister()
        self._joint_sub.unregister()
        self._diag.unregister()
        self._broadcaster.pub_tf.unregister()


def _listener_class() -> type:
    """tf2_ros.TransformListener that also records the stamps (defined once ROS is imported)."""
    global _IndexedListener
    if _IndexedListener is None:
        import tf2_ros

        class IndexedListener(tf2_ros.TransformListener):
            def __init__(self, buffer: Any, stamps: TfStamps) -> None:
                self.stamps = stamps
                super().__init__(buffer)

            def check_for_reset(self) -> None:
                before = self.last_update
                super().check_for_reset()
                if self.last_update < before:   # time jumped back: tf2 cleared its buffer
                    self.stamps.clear()

            def callback(self, data: Any) -> None:
                super().callback(data)
                for t in data.transforms:
                    self.stamps.add(t.header.frame_id, t.child_frame_id,
                                    t.header.stamp.to_sec(), static=False)

            def static_callback(self, data: Any) -> None:
                super().static_callback(data)
                for t in data.transforms:
                    self.stamps.add(t.header.frame_id, t.child_frame_id, 0.0, static=True)

        _IndexedListener = IndexedListener
    return _IndexedListener


_IndexedListener: type | None = None


# --- a simulated robot -----------------------------------------------------------------------


@dataclass
class Trajectory:
    """The robot's truth: T_map_base at times ``t`` (seconds from the start), joints optional."""

    t: np.ndarray                                   # (N,), increasing
    T_map_base: np.ndarray                          # (N, 4, 4)
    joint_names: list[str] = field(default_factory=list)
    joints: np.ndarray | None = None                # (N, J)

    def save(self, path: Path) -> Path:
        extra = {} if self.joints is None else {"joints": self.joints}
        np.savez(path, t=self.t, T_map_base=self.T_map_base,
                 joint_names=np.array(self.joint_names, dtype=str), **extra)
        return Path(path)

    @classmethod
    def load(cls, path: Path) -> Trajectory:
        with np.load(path) as z:
            return cls(z["t"].astype(np.float64), z["T_map_base"].astype(np.float64),
                       [str(n) for n in z["joint_names"]] if "joint_names" in z else [],
                       z["joints"].astype(np.float64) if "joints" in z else None)

    def pose(self, s: float) -> np.ndarray:
        """T_map_base at s seconds from the start (clamped to the ends)."""
        t = self.t
        if s <= t[0]:
            return self.T_map_base[0].copy()
        if s >= t[-1]:
            return self.T_map_base[-1].copy()
        i = int(np.searchsorted(t, s))
        a = (s - t[i - 1]) / (t[i] - t[i - 1])
        return interpolate_T(self.T_map_base[i - 1], self.T_map_base[i], a)

    def joints_at(self, s: float) -> dict[str, float]:
        if self.joints is None or not self.joint_names:
            return {}
        vals = [float(np.interp(s, self.t, self.joints[:, j]))
                for j in range(len(self.joint_names))]
        return dict(zip(self.joint_names, vals, strict=True))


def play(traj: Trajectory, t0: float, rate_hz: float = 50.0, odom_rate_hz: float = 20.0,
         joints_rate_hz: float = 50.0, gaps: list[tuple[float, float]] | None = None,
         map_frame: str = "map", odom_frame: str = "odom", base_frame: str = "base_footprint",
         T_map_odom: np.ndarray | None = None, hold_s: float = 0.0) -> None:
    """Publish ``traj`` as a robot would (this process's node must be started): tf
    ``map`` -> ``odom`` at ``odom_rate_hz`` (a constant ``T_map_odom``, as a localiser's) and
    ``odom`` -> ``base_footprint`` at ``rate_hz``, joint_states at ``joints_rate_hz``, stamped
    with the robot's clock; the pose at stamp ``t`` is ``traj.pose(t - t0)``. Nothing is
    published during ``gaps`` (seconds from t0). Returns ``hold_s`` after the trajectory ends.
    """
    rospy = import_ros()
    import tf2_ros
    from sensor_msgs.msg import JointState

    T_mo = np.eye(4) if T_map_odom is None else np.asarray(T_map_odom, np.float64)
    T_om = inv_T(T_mo)
    br = tf2_ros.TransformBroadcaster()
    jpub = rospy.Publisher("joint_states", JointState, queue_size=100)
    end = t0 + float(traj.t[-1]) + hold_s
    rates = {"base": rate_hz, "odom": odom_rate_hz, "joints": joints_rate_hz}
    due = {k: t0 for k, r in rates.items() if r > 0}
    while not rospy.is_shutdown():
        now = rospy.get_time()
        if now >= end:
            return
        k = min(due, key=due.get)
        if due[k] > now:
            time.sleep(min(due[k] - now, 0.05))
            continue
        due[k] += 1.0 / rates[k]
        s = now - t0
        if s < 0 or any(a <= s < b for a, b in gaps or []):
            continue
        stamp = rospy.Time.from_sec(now)
        if k == "base":
            br.sendTransform(transform_msg(T_om @ traj.pose(s), odom_frame, base_frame, stamp))
        elif k == "odom":
            br.sendTransform(transform_msg(T_mo, map_frame, odom_frame, stamp))
        elif traj.joint_names:
            js = JointState()
            js.header.stamp = stamp
            j = traj.joints_at(s)
            js.name, js.position = list(j), list(j.values())
            jpub.publish(js)


def _main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m robocal.relay.ros1",
                                description="ROS 1 helpers for the relay.")
    sub = p.add_subparsers(dest="cmd", required=True)
    pl = sub.add_parser("play", help="publish a simulated robot's tf and joint_states")
    pl.add_argument("trajectory", type=Path, help=".npz: t, T_map_base, joint_names, joints")
    pl.add_argument("--t0", type=float, default=None,
                    help="robot-clock time of the trajectory's t=0 (default: now + --lead)")
    pl.add_argument("--lead", type=float, default=1.0,
                    help="without --t0: start this long after the node is up, s")
    pl.add_argument("--rate", type=float, default=50.0, help="odom -> base tf rate, Hz")
    pl.add_argument("--odom-rate", type=float, default=20.0, help="map -> odom tf rate, Hz")
    pl.add_argument("--gap", type=float, nargs=2, action="append", default=[],
                    metavar=("FROM", "TO"), help="publish nothing from..to (s after t0)")
    pl.add_argument("--odom-offset", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                    metavar=("X", "Y", "YAW"), help="the constant map -> odom transform")
    pl.add_argument("--hold", type=float, default=1.0, help="keep going after the end, s")
    a = p.parse_args(argv)
    traj = Trajectory.load(a.trajectory)
    init_node("robocal_robot_player")
    import rospy

    t0 = a.t0 if a.t0 is not None else rospy.get_time() + a.lead
    x, y, yaw = a.odom_offset
    T_mo = make_T(rot_z(yaw), [x, y, 0.0])
    print(f"playing t0={t0:.6f}", flush=True)
    play(traj, t0, a.rate, a.odom_rate, gaps=[tuple(g) for g in a.gap], T_map_odom=T_mo,
         hold_s=a.hold)
    rospy.signal_shutdown("done")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
