"""Where everything is at time t: the robot's drive, the walking head, the robot's localisation.

Times are seconds on one clock (the sensor's); the session starts at ``t0``. The map is the
simulation frame (z up, ROBOT.md); the headset's world is a y-up frame with its own anchor.

- ``RobotPath``: the robot drives a loop (an ellipse) at a steady pace, heading along it.
- ``HeadPath``: a person walks around the robot at head height, looking roughly at it, with
  the slow wander of a real head (smooth, not per-frame jitter, which a 45 Hz sensor would
  show as shaking).
- ``ArmMotion``: the arm at work: it holds a pose, moves to the next, holds again.
- ``Localisation``: the robot's own pose reports (AMCL-like), at their own rate, with noise
  and a delivery latency. A depth frame needs the robot's pose *at the frame's time*, not the
  latest report: ``PoseBuffer.at`` interpolates between the reports around it, which is what
  a real client does (ROS ``message_filters`` / tf lookups at a stamp).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from robocal.geometry.transforms import inv_T, make_T, rot_z
from robocal.geometry.upright import R_zup_from_yup
from robocal.model.synth import ArmJoint, arm_pose_within_limits, look_at, movable_joints


@dataclass(frozen=True)
class RobotPath:
    """The robot's true pose in the map, T_map_base(t): a loop driven at a steady pace."""

    center: tuple[float, float] = (0.0, 0.0)
    semi_axes: tuple[float, float] = (1.2, 0.8)  # m, along the loop's own x and y
    orientation: float = 0.0  # rad, the loop's x axis in the map
    speed_mps: float = 0.3  # mean speed along the loop; 0: stands still
    direction: int = 1  # +1 counter-clockwise, -1 clockwise
    phase: float = 0.0  # rad, where on the loop it is at t0
    t0: float = 0.0

    def _u(self, t: float) -> float:
        # The loop's parameter advances at a constant rate, so the speed varies a little
        # with the curvature, as a driven robot's does.
        mean_radius = 0.5 * (self.semi_axes[0] + self.semi_axes[1])
        return self.phase + self.direction * self.speed_mps / mean_radius * (t - self.t0)

    def pose(self, t: float) -> np.ndarray:
        u = self._u(t)
        a, b = self.semi_axes
        R_loop = rot_z(self.orientation)[:2, :2]
        xy = np.asarray(self.center) + R_loop @ np.array([a * math.cos(u), b * math.sin(u)])
        tangent = R_loop @ (self.direction * np.array([-a * math.sin(u), b * math.cos(u)]))
        yaw = math.atan2(tangent[1], tangent[0])
        return make_T(rot_z(yaw), [xy[0], xy[1], 0.0])


@dataclass(frozen=True)
class ArmMotion:
    """The arm's joint positions q(t) (ROBOT.md: radians, keyed by the URDF's joint names).

    Knots ``(times[i], poses[i])``: between two equal poses the arm holds, between two
    different ones it moves, eased in and out (q follows 0.5 - 0.5 cos(pi s), so it starts and
    stops at rest). Before the first knot it holds the first pose, after the last the last."""

    names: tuple[str, ...]
    times: tuple[float, ...]  # (K,) s, increasing
    poses: np.ndarray  # (K, J) radians, column j for names[j]

    @classmethod
    def hold(cls, joints: list[ArmJoint], t0: float = 0.0) -> ArmMotion:
        """The profile's pose, held (the transport pose of ROBOT.md)."""
        movable = movable_joints(joints)
        return cls(tuple(j.name for j in movable), (t0,),
                   np.array([[j.default for j in movable]], dtype=np.float64))

    @classmethod
    def draw(cls, joints: list[ArmJoint], rng: np.random.Generator, t0: float,
             duration_s: float, hold_s: tuple[float, float] = (2.0, 8.0),
             move_s: tuple[float, float] = (2.0, 5.0), max_speed_rad_s: float = 1.0,
             ) -> ArmMotion:
        """A working arm over ``duration_s`` from ``t0``: the profile's pose first, then poses
        drawn within 90 % of the URDF's limits (as model.synth's ``arm="random"``), each held
        for ``hold_s`` and reached in ``move_s``, slower where the move is long: no joint
        faster than ``max_speed_rad_s`` at the middle of a move (the iiwa's own limits are
        1.5-2.3 rad/s; a working arm near people runs well below them)."""
        base = cls.hold(joints, t0)
        movable = movable_joints(joints)
        times, poses = [t0], [base.poses[0]]
        t = t0
        while t < t0 + duration_s:
            t += float(rng.uniform(*hold_s))
            times.append(t)
            poses.append(poses[-1])
            nxt = np.array(list(arm_pose_within_limits(movable, rng).values()))
            # The eased move's peak speed is pi/2 times its mean.
            fastest = 0.5 * np.pi * float(np.max(np.abs(nxt - poses[-1]), initial=0.0))
            t += max(float(rng.uniform(*move_s)), fastest / max_speed_rad_s)
            times.append(t)
            poses.append(nxt)
        return cls(base.names, tuple(times), np.array(poses))

    def at(self, t: float) -> dict[str, float]:
        i = bisect.bisect_right(self.times, t) - 1
        if i < 0:
            q = self.poses[0]
        elif i >= len(self.times) - 1:
            q = self.poses[-1]
        else:
            s = (t - self.times[i]) / (self.times[i + 1] - self.times[i])
            s = 0.5 - 0.5 * math.cos(math.pi * s)
            q = (1 - s) * self.poses[i] + s * self.poses[i + 1]
        return {n: float(v) for n, v in zip(self.names, q, strict=True)}


@dataclass(frozen=True)
class HeadPath:
    """The headset's camera, T_map_camera(t): walking around the robot, looking at it."""

    robot: RobotPath
    target_base: tuple[float, float, float] = (0.155, 0.0, 0.62)  # what it looks at (box centre)
    distance_m: float = 2.3  # mean horizontal distance to the target
    distance_swing_m: float = 0.7  # it walks in and out by this much
    walk_speed_mps: float = 0.35  # speed around the robot (relative to it)
    direction: int = 1
    azimuth: float = 0.0  # rad, where around the robot it starts (map frame)
    height_m: float = 1.65
    wander_m: float = 0.12  # amplitude of the gaze's slow wander about the target
    t0: float = 0.0

    def pose(self, t: float) -> np.ndarray:
        s = t - self.t0
        T_mb = self.robot.pose(t)
        target = T_mb[:3, :3] @ np.asarray(self.target_base) + T_mb[:3, 3]
        r = self.distance_m + self.distance_swing_m * math.sin(2 * math.pi * s / 23.0)
        az = self.azimuth + self.direction * self.walk_speed_mps * s / self.distance_m
        # Head bob at a walking cadence (~1.8 Hz), a few centimetres.
        eye = np.array([target[0] + r * math.cos(az), target[1] + r * math.sin(az),
                        self.height_m + 0.02 * math.sin(2 * math.pi * 1.8 * s)])
        # Incommensurate periods: the wander never repeats within a session.
        wander = self.wander_m * np.array([math.sin(0.71 * s + 0.3), math.sin(0.53 * s + 1.9),
                                           0.5 * math.sin(0.37 * s + 4.1)])
        roll = math.radians(3.0) * math.sin(0.29 * s + 0.7)
        return look_at(eye, target + wander, roll)


@dataclass(frozen=True)
class LocalisationConfig:
    rate_hz: float = 15.0  # AMCL / a SLAM's tf, typically 10 to 30 Hz
    latency_s: float = 0.05  # from a pose's stamp to its arrival at the client
    sigma_m: float = 0.02  # per report, in x and y
    sigma_yaw_deg: float = 0.5

    @property
    def pairing_delay_s(self) -> float:
        """How long after a frame's capture the report after it has surely arrived."""
        return self.latency_s + 1.0 / self.rate_hz


@dataclass(frozen=True)
class PoseReport:
    stamp: float  # the time the pose is for
    arrival: float  # when the client has it
    T_map_base: np.ndarray


class PoseBuffer:
    """Pose reports in stamp order, and the pose at any time between them."""

    def __init__(self, max_extrapolation_s: float = 0.0) -> None:
        self.stamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self.max_extrapolation_s = max_extrapolation_s

    def add(self, stamp: float, T_map_base: np.ndarray) -> None:
        i = bisect.bisect(self.stamps, stamp)
        self.stamps.insert(i, stamp)
        self.poses.insert(i, np.asarray(T_map_base, dtype=np.float64))

    def latest(self) -> np.ndarray | None:
        return self.poses[-1] if self.poses else None

    def at(self, t: float) -> np.ndarray | None:
        """The pose at ``t``: interpolated between the reports around it (translation linearly,
        rotation by slerp); None outside the reports (beyond the last by more than
        ``max_extrapolation_s``, which then holds the last pose)."""
        if not self.stamps or t < self.stamps[0]:
            return None
        i = bisect.bisect_right(self.stamps, t)
        if i == len(self.stamps):
            return self.poses[-1] if t - self.stamps[-1] <= self.max_extrapolation_s else None
        t_a, t_b = self.stamps[i - 1], self.stamps[i]
        T_a, T_b = self.poses[i - 1], self.poses[i]
        w = (t - t_a) / (t_b - t_a)
        rots = Rotation.from_matrix(np.stack([T_a[:3, :3], T_b[:3, :3]]))
        R = Slerp([0.0, 1.0], rots)(w).as_matrix()
        return make_T(R, (1 - w) * T_a[:3, 3] + w * T_b[:3, 3])


@dataclass
class Localisation:
    """The robot's simulated localisation: noisy reports of ``robot`` at ``cfg.rate_hz``."""

    robot: RobotPath
    cfg: LocalisationConfig
    start: float
    end: float
    seed: int = 0
    reports: list[PoseReport] = field(init=False)
    _arrivals: list[float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        dt = 1.0 / self.cfg.rate_hz
        # Reports from a little before the first frame: a client that starts mid-stream
        # already holds a few.
        n = int(math.ceil((self.end - self.start) / dt)) + 3
        self.reports = []
        for k in range(n):
            stamp = self.start - 2 * dt + k * dt
            noise = make_T(rot_z(math.radians(rng.normal(0, self.cfg.sigma_yaw_deg))),
                           [*rng.normal(0, self.cfg.sigma_m, size=2), 0.0])
            self.reports.append(PoseReport(stamp, stamp + self.cfg.latency_s,
                                           self.robot.pose(stamp) @ noise))
        self._arrivals = [r.arrival for r in self.reports]

    def received_by(self, now: float) -> PoseBuffer:
        """What the client holds at time ``now``: the reports that have arrived."""
        # Arrivals are in stamp order (one latency for all), so that is a prefix.
        n = bisect.bisect_right(self._arrivals, now)
        buf = PoseBuffer()
        buf.stamps = [r.stamp for r in self.reports[:n]]
        buf.poses = [r.T_map_base for r in self.reports[:n]]
        return buf

    def pose_for_frame(self, t: float) -> np.ndarray | None:
        """T_map_base for a frame captured at ``t``: the reports' pose at ``t``, paired once
        the report after ``t`` has arrived (the client holds the frame that long)."""
        return self.received_by(t + self.cfg.pairing_delay_s).at(t)


def random_world_anchor(rng: np.random.Generator) -> np.ndarray:
    """T_map_world of a headset session: y up, anchored anywhere near the map, any heading
    (as model.synth draws it), at head height above the floor."""
    R = rot_z(rng.uniform(-np.pi, np.pi)) @ R_zup_from_yup()
    t = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(1.2, 1.9)])
    return make_T(R, t)


@dataclass
class Scenario:
    """One simulated session: the truth, and what the headset and the robot report."""

    T_map_world: np.ndarray
    robot: RobotPath
    head: HeadPath
    localisation: Localisation
    rate_hz: float
    t0: float
    n_frames: int

    def times(self) -> list[float]:
        return [self.t0 + k / self.rate_hz for k in range(self.n_frames)]

    def T_world_camera(self, t: float) -> np.ndarray:
        return inv_T(self.T_map_world) @ self.head.pose(t)


def make_scenario(seed: int, rate_hz: float, n_frames: int, max_range_m: float = 4.0,
                  loc: LocalisationConfig | None = None) -> Scenario:
    """A session drawn from ``seed``. ``max_range_m`` (the sensor's) sets how far the head
    stays: AHAT sees 1 m, so its wearer crouches close; long throw sees 4 m."""
    rng = np.random.default_rng([seed, 7])
    t0 = float(rng.uniform(100, 1000))  # the sensor clock does not start at 0
    robot = RobotPath(center=tuple(rng.uniform(-0.5, 0.5, size=2)),
                      semi_axes=(float(rng.uniform(0.9, 1.4)), float(rng.uniform(0.6, 0.9))),
                      orientation=float(rng.uniform(-np.pi, np.pi)),
                      speed_mps=float(rng.uniform(0.15, 0.4)),
                      direction=int(rng.choice([-1, 1])),
                      phase=float(rng.uniform(-np.pi, np.pi)), t0=t0)
    # AHAT sees 1 m: standing, it would see nothing but the arm's tip (the Husky is 0.4 m
    # tall), so its wearer crouches beside the robot, the head about 1 m up.
    far = max_range_m >= 2.0
    height = float(rng.uniform(1.5, 1.8)) if far else float(rng.uniform(0.95, 1.1))
    head = HeadPath(robot, distance_m=2.3 if far else 0.95,
                    distance_swing_m=0.6 if far else 0.08,
                    walk_speed_mps=float(rng.uniform(0.25, 0.5)),
                    direction=int(rng.choice([-1, 1])),
                    azimuth=float(rng.uniform(-np.pi, np.pi)), height_m=height, t0=t0)
    duration = n_frames / rate_hz
    localisation = Localisation(robot, loc or LocalisationConfig(), t0, t0 + duration,
                                seed=int(rng.integers(1 << 31)))
    return Scenario(random_world_anchor(rng), robot, head, localisation, rate_hz, t0, n_frames)
