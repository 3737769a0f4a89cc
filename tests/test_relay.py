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
