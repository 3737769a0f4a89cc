"""The robot side of the relay: one small interface, an in-memory implementation, the clock.

The relay (``robocal.relay.relay``) talks to the robot only through :class:`RobotLink`:

- ``pose_at(t_robot, max_wait_s)``: the robot's pose in the map (``T_map_base``, ROBOT.md) at a
  time on the robot's clock, interpolated between localisation samples (in ROS: the tf from
  ``map`` to ``base_footprint``). It may wait up to ``max_wait_s`` for a sample after ``t`` to
  arrive; it returns ``None`` when no sample is near enough (stale): the relay then sends the
  frame without ``T_map_base``, never with a wrong one. ``RobotPose.age_s`` is the distance in
  time from ``t`` to the nearest sample used.
- ``joints_at(t_robot)``: the joint positions (``joint_states``) nearest ``t``, or ``None``.
- ``publish_calibration(T_map_world, status, sigma_t_m, sigma_yaw_deg)``: the fused
  calibration (PROTOCOL.md ``Fused``); an implementation publishes the tf only when
  ``status == "locked"`` and the status always (in ROS: a diagnostics topic).
  ``T_map_world`` may be ``None`` (status ``searching``).
- ``close()``.

Implementations: :class:`TrajectoryRobot` here (samples fed in memory: tests, runs without a
robot), ``robocal.relay.ros1.Ros1Link`` (ROS 1), a ROS 2 one would be one file more.

STABILITY: other modules implement this interface. Changes to this file are additive only
(new optional arguments, new helpers); the signatures below do not change.
"""
from __future__ import annotations

import bisect
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

#: hl2ss timestamps are Windows QueryPerformanceCounter values in 100 ns units (10 MHz).
QPC_HZ = 10_000_000
#: Seconds from the Windows FILETIME epoch (1601-01-01) to the Unix epoch (1970-01-01).
FILETIME_TO_UNIX_S = 11_644_473_600


@dataclass(frozen=True)
class RobotPose:
    T_map_base: np.ndarray      # 4x4 float64
    stamp: float                # robot clock seconds: the time the pose is for
    age_s: float                # |t_query - nearest sample stamp|


@runtime_checkable
class RobotLink(Protocol):
    def pose_at(self, t_robot: float, max_wait_s: float) -> RobotPose | None: ...

    def joints_at(self, t_robot: float) -> dict[str, float] | None: ...

    def publish_calibration(self, T_map_world: np.ndarray | None, status: str,
                            sigma_t_m: float, sigma_yaw_deg: float) -> None: ...

    def close(self) -> None: ...


# --- interpolation -------------------------------------------------------------------------

def quat_from_R(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def R_from_quat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(min(d, 1.0))
    return (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)


def interpolate_T(T0: np.ndarray, T1: np.ndarray, a: float) -> np.ndarray:
    """Pose between T0 (a = 0) and T1 (a = 1): linear in translation, slerp in rotation."""
    T = np.eye(4)
    T[:3, :3] = R_from_quat(slerp(quat_from_R(T0[:3, :3]), quat_from_R(T1[:3, :3]), a))
    T[:3, 3] = (1 - a) * np.asarray(T0[:3, 3]) + a * np.asarray(T1[:3, 3])
    return T


# --- the in-memory robot -------------------------------------------------------------------

@dataclass
class Published:
    T_map_world: np.ndarray | None
    status: str
    sigma_t_m: float
    sigma_yaw_deg: float
    tf: bool                    # whether a tf was (would be) published: only when locked


@dataclass
class TrajectoryRobot:
    """A RobotLink fed with (stamp, T_map_base) samples in memory.

    ``pose_at(t)`` interpolates between the samples around ``t`` when they are at most
    ``max_gap_s`` apart; outside the samples it returns the end sample when it is within
    ``max_age_s`` of ``t``; otherwise ``None`` (stale). ``max_wait_s`` waits for a sample after
    ``t`` to be added (by another thread) before giving up on interpolation.
    What the relay publishes is recorded in ``published`` (tf only when locked).
    """

    max_gap_s: float = 0.5
    max_age_s: float = 0.1
    frame_id: str = "map"
    child_frame_id: str = "hl2_world"
    published: list[Published] = field(default_factory=list)
    _stamps: list[float] = field(default_factory=list, repr=False)
    _poses: list[np.ndarray] = field(default_factory=list, repr=False)
    _joints: list[tuple[float, dict[str, float]]] = field(default_factory=list, repr=False)
    _cond: threading.Condition = field(default_factory=threading.Condition, repr=False)
    closed: bool = False

    def add(self, stamp: float, T_map_base: np.ndarray) -> None:
        T = np.asarray(T_map_base, dtype=np.float64).reshape(4, 4)
        with self._cond:
            i = bisect.bisect(self._stamps, stamp)
            self._stamps.insert(i, float(stamp))
            self._poses.insert(i, T)
            self._cond.notify_all()

    def add_joints(self, stamp: float, joints: dict[str, float]) -> None:
        with self._cond:
            self._joints.append((float(stamp), dict(joints)))
            self._joints.sort(key=lambda s: s[0])

    def _lookup(self, t: float) -> RobotPose | None:
        st = self._stamps
        if not st:
            return None
        i = bisect.bisect_left(st, t)
        if i < len(st) and st[i] == t:
            return RobotPose(self._poses[i].copy(), t, 0.0)
        if 0 < i < len(st):
            t0, t1 = st[i - 1], st[i]
            if t1 - t0 <= self.max_gap_s:
                a = (t - t0) / (t1 - t0)
                T = interpolate_T(self._poses[i - 1], self._poses[i], a)
                return RobotPose(T, t, min(t - t0, t1 - t))
            return None
        j = 0 if i == 0 else len(st) - 1
        age = abs(t - st[j])
        if age <= self.max_age_s:
            return RobotPose(self._poses[j].copy(), st[j], age)
        return None

    def pose_at(self, t_robot: float, max_wait_s: float = 0.0) -> RobotPose | None:
        deadline = time.monotonic() + max(0.0, max_wait_s)
        with self._cond:
            while True:
                after = bool(self._stamps) and self._stamps[-1] >= t_robot
                left = deadline - time.monotonic()
                if after or left <= 0 or self.closed:
                    return self._lookup(t_robot)
                self._cond.wait(left)

    def joints_at(self, t_robot: float) -> dict[str, float] | None:
        with self._cond:
            if not self._joints:
                return None
            best = min(self._joints, key=lambda s: abs(s[0] - t_robot))
            if abs(best[0] - t_robot) > self.max_gap_s:
                return None
            return dict(best[1])

    def publish_calibration(self, T_map_world: np.ndarray | None, status: str,
                            sigma_t_m: float, sigma_yaw_deg: float) -> None:
        T = None if T_map_world is None else np.asarray(T_map_world, np.float64).reshape(4, 4)
        self.published.append(Published(T, status, float(sigma_t_m), float(sigma_yaw_deg),
                                        tf=status == "locked" and T is not None))

    @property
    def last_tf(self) -> np.ndarray | None:
        """The latest T_map_world published as a tf (locked), or None."""
        for p in reversed(self.published):
            if p.tf:
                return p.T_map_world
        return None

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


# --- the clock -----------------------------------------------------------------------------

@dataclass(frozen=True)
class HeadsetClock:
    """hl2ss QPC timestamps (100 ns ticks) to robot-clock seconds.

    ``utc_offset_ticks``: what hl2ss's time service reports: the headset's UTC time as a
    Windows FILETIME (100 ns ticks since 1601) minus its QPC, so that
    ``qpc + utc_offset_ticks`` is a FILETIME. The robot's clock is taken as Unix time (ROS time
    on an NTP-synced robot); ``extra_offset_s`` is added for a robot clock that is off from UTC
    (robot_time = utc_unix + extra_offset_s), or to correct a known skew.
    """

    utc_offset_ticks: int = 0
    extra_offset_s: float = 0.0

    def to_robot(self, qpc_ticks: int) -> float:
        unix_ticks = int(qpc_ticks) + int(self.utc_offset_ticks) - FILETIME_TO_UNIX_S * QPC_HZ
        return unix_ticks / QPC_HZ + self.extra_offset_s

    def to_qpc(self, t_robot: float) -> int:
        """The inverse (for stand-ins and tests), to a tick or two (float seconds)."""
        unix_ticks = int(round((t_robot - self.extra_offset_s) * QPC_HZ))
        return unix_ticks + FILETIME_TO_UNIX_S * QPC_HZ - int(self.utc_offset_ticks)
