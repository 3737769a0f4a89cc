"""Synthetic HoloLens depth of a robot in randomised rooms, rendered with pybullet on the CPU.

Each *sequence* is one room, one headset session and one stretch of the robot's driving:
the map frame is the simulation frame (z up), the headset's world frame has its own anchor
(y up, unrelated to the map), and every frame carries what a real headset plus ROS would send
(depth, T_world_camera, T_map_base with localisation noise) and its ground truth.

Rendering goes through the sensor's LUT: a finer pinhole image covering the LUT's field of
view is rendered, then sampled along each pixel's own ray, so a distorted lens is honoured.
Time-of-flight artefacts follow: flying pixels at depth edges, dropouts, 0 for no return,
values beyond the range limits left in; with ``tof="full"`` (synth-3) a returned-power model
(per-body albedo, incidence, distance) sets the range noise, drops weak and saturated returns,
biases concave corners by multipath and fades the far range. Rooms hold people (standing or
walking), shelves, carts and sometimes an occluder between the headset and the robot.
docs/dataset.md lists every option.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from robocal.geometry.boxes import bev_intersection_pairs, box_from_T
from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import inv_T, make_T, rot_x, rot_y, rot_z, rpy_to_R, yaw_of
from robocal.geometry.upright import R_zup_from_yup
from robocal.model.dataset import LABELLED, NO_ROBOT, Dataset, DepthFrame, Label, RobotLabel
from robocal.model.profiles import RobotProfile, load_profile

# synth-2: the headset world's origin lies in the room (synth-1: up to 28 m away); the
# detector's view (points and boxes in the upright frame) is the same for both.
# synth-3 (issue #12): a time-of-flight model driven by returned power (per-body albedo,
# incidence, distance: noise, weak-return dropout, saturation, multipath near concave corners,
# a per-sequence range fade; tof="full"), people standing and walking, occluders between the
# headset and the robot, shelves and carts, distances 0.8-5 m. With tof="basic",
# n_people=(0, 0), p_occluder=0, n_shelves=n_carts=(0, 0) and distance_m=(0.9, 4.0) the frames
# and labels are synth-2's, byte for byte (every new draw comes from its own random stream),
# but for the frame times, which synth-3 fixes: one start per sequence, then the sensor's rate.
GENERATOR_VERSION = "synth-3"

# Robots that are not the target, placed on the floor as distractors: (urdf, scale range).
DISTRACTORS: list[tuple[str, tuple[float, float]]] = [
    ("r2d2.urdf", (0.8, 1.3)),
    ("racecar/racecar.urdf", (1.5, 3.0)),
    ("franka_panda/panda.urdf", (1.0, 1.0)),
    ("kuka_iiwa/model.urdf", (1.0, 1.0)),
    ("xarm/xarm6_robot.urdf", (1.0, 1.2)),
    ("a1/a1.urdf", (1.0, 1.5)),
    ("laikago/laikago_toes_zup.urdf", (1.0, 1.0)),
    ("quadruped/minitaur.urdf", (1.0, 1.5)),
    ("husky/husky.urdf", (1.0, 1.0)),  # the base alone: only the arm makes it the target
]
# The decoys drawn most often: the Husky without its arm, the iiwa without its base.
_DECOY_ROBOTS = tuple(next(k for k, (u, _) in enumerate(DISTRACTORS) if u == name)
                      for name in ("husky/husky.urdf", "kuka_iiwa/model.urdf"))
# Furniture and clutter from pybullet_data: (urdf, scale range).
FURNITURE: list[tuple[str, tuple[float, float]]] = [
    ("table/table.urdf", (0.9, 1.4)),
    ("table_square/table_square.urdf", (0.9, 1.3)),
    ("tray/traybox.urdf", (1.0, 2.0)),
    ("cube.urdf", (0.3, 0.9)),
    ("sphere2.urdf", (0.3, 0.8)),
    ("duck_vhacd.urdf", (3.0, 6.0)),
    ("teddy_vhacd.urdf", (4.0, 8.0)),
    ("objects/mug.urdf", (2.0, 5.0)),
]


@dataclass
class SynthConfig:
    """Scene and sensor randomisation; defaults are what `robocal synth` renders."""

    frames_per_sequence: int = 10
    p_robot_absent: float = 0.12  # sequences without the robot
    p_look_away: float = 0.06  # frames aimed away from the robot
    p_partial: float = 0.15  # sequences aimed off the robot (partly out of view)
    # How far off: the aim point's offset from the robot's box centre, sigma in metres
    # (horizontal; half that vertically). 0.7 leaves most of the robot in a long-throw view;
    # at 1.0 and 0.8-2.5 m, about a fifth of the robots keep at most a third of their box
    # in view and a quarter of the frames lose the robot (docs/real-data.md, "What the
    # composites show").
    partial_aim_sigma_m: float = 0.7
    # Sequences in which the headset looks down at the floor around the robot instead of at
    # it, as someone looking at a desk, a cart or the floor near the robot does: pitched
    # down look_down_pitch_deg, turned up to look_down_yaw_deg off the robot's direction, so
    # that the image's edges cut the robot from above (its top and arm out of the picture,
    # as in most composites of real recordings: docs/real-data.md). 0 (the default) draws
    # nothing, so sets rendered without it are unchanged.
    p_look_down: float = 0.0
    look_down_pitch_deg: tuple[float, float] = (20.0, 55.0)
    look_down_yaw_deg: float = 40.0
    # Headset to robot box centre, horizontal: from arm's length to beyond the long-throw
    # range (points past sensor.max_m are cut; a frame without robot points is no-robot).
    distance_m: tuple[float, float] = (0.8, 5.0)
    head_height_m: tuple[float, float] = (1.45, 1.85)
    walk_speed_mps: tuple[float, float] = (0.1, 1.2)
    robot_speed_mps: tuple[float, float] = (0.0, 0.6)
    room_size_m: tuple[float, float] = (9.0, 16.0)
    n_furniture: tuple[int, int] = (4, 14)
    n_distractors: tuple[int, int] = (0, 3)
    n_boxes: tuple[int, int] = (2, 8)  # procedural cabinets, crates, pillars
    # Robot-free sequences with a look-alike standing where the robot would be, in the
    # middle of the view: a cabinet of the robot's size (maybe with something on top), a
    # Husky alone or another robot. 0 (the default) draws nothing, so sets rendered
    # without it are unchanged.
    p_decoy: float = 0.0
    # The arm: "transport" holds the profile's pose; "random" moves it, each sequence from one
    # pose drawn within the URDF's joint limits to another, as a working arm does. The labels
    # stay the base's box (ROBOT.md); every frame records the joint positions it rendered.
    arm: str = "transport"
    oversample: float = 1.3  # render focal length relative to the sensor's
    # Localisation noise on the reported T_map_base (AMCL-like), per frame.
    loc_sigma_m: float = 0.02
    loc_sigma_yaw_deg: float = 0.5
    # Time-of-flight artefacts.
    artefacts: bool = True
    noise_sigma0_m: float = 0.002
    noise_sigma_per_m2: float = 0.001  # sigma = s0 + s2 * D^2
    p_flying: float = 0.35  # chance that a depth-edge pixel mixes both surfaces
    edge_jump_m: float = 0.08
    p_dropout: float = 0.01  # random pixels with no return
    n_dark_patches: tuple[int, int] = (0, 4)  # low-reflectivity blobs with no return
    # "full": the returned-power model below on top of the artefacts above (synth-3);
    # "basic": the artefacts above only, noise sigma = s0 + s2 * D^2 (synth-2).
    tof: str = "full"
    # Infrared albedo per body, drawn once per sequence: scenery (furniture, boxes, shelves,
    # carts, distractor robots), the floor and walls, people (legs, torso and arms, head each
    # their own draw), and the robot's parts in the profile's order (husky_iiwa: the Husky's
    # black plastic, the iiwa's light paint; further parts take ``albedo``).
    albedo: tuple[float, float] = (0.08, 0.9)
    albedo_room: tuple[float, float] = (0.25, 0.8)
    albedo_people: tuple[float, float] = (0.05, 0.6)
    albedo_robot_parts: tuple[tuple[float, float], ...] = ((0.06, 0.2), (0.45, 0.85))
    # Returned power relative to an albedo-0.5 surface facing the sensor at 2 m:
    # P = gain * (albedo / 0.5) * cos(incidence) * (2 m / D)^2, the gain drawn per sequence
    # (exposure, ambient light, emitter differences between devices).
    power_gain: tuple[float, float] = (0.6, 1.6)
    noise_sigma_power_m: float = 0.004  # sigma = s0 + this / sqrt(P) (replaces the D^2 law)
    min_power: float = 0.02  # below: no return; from 1x to 2x this, returns fade in
    saturation_power: float = 25.0  # above: saturated, marked invalid (0) as HL2 does
    # Multipath: up to this positive bias (reads too far) where the surfaces around a pixel
    # bend towards the camera (a concave corner), over a window of this many pixels each side.
    multipath_max_m: float = 0.03
    multipath_window_px: int = 12
    # Long-throw range fade: per sequence a cut at this fraction of sensor.max_return_m,
    # returns beyond it dropping out linearly to none range_fade_m further on.
    range_cut_frac: tuple[float, float] = (0.55, 1.0)
    range_fade_m: float = 1.0
    # People (synth-3): humans built from boxes, cylinders and a sphere, 1.5-1.95 m tall,
    # standing (swaying, turning a little) or walking; about a third each placed anywhere in
    # the room, near the robot, or ahead of the headset in its view.
    n_people: tuple[int, int] = (0, 3)
    person_height_m: tuple[float, float] = (1.5, 1.95)
    p_walking: float = 0.6
    person_speed_mps: tuple[float, float] = (0.3, 1.4)
    # Sequences with something (a crate, a table, a person, a cart) between the headset and
    # the robot, set beside the middle frame's line of sight so that it hides one side of the
    # robot and never the whole of it.
    p_occluder: float = 0.25
    n_shelves: tuple[int, int] = (0, 3)  # tall shelving: side panels and 3-6 boards
    n_carts: tuple[int, int] = (0, 2)  # a tray on four thin legs, a lower shelf, a handle
    # Sequences in which the robot stands among things, as a working robot does: beside a
    # table, a shelf, a plant, a crate, a cart or a person, 3-40 cm off its box. Otherwise
    # nothing stands within 0.85 m of the robot's box centre plus the object's own size
    # (build_room's keep-out), a clear ring no real room keeps. 0 (the default) draws
    # nothing, so sets rendered without it are unchanged.
    p_crowded: float = 0.0
    n_crowd: tuple[int, int] = (1, 4)
    crowd_gap_m: tuple[float, float] = (0.03, 0.4)

    def __post_init__(self) -> None:
        if self.tof not in ("full", "basic"):
            raise ValueError(f"tof must be 'full' or 'basic', got {self.tof!r}")
        lo, hi = self.look_down_pitch_deg
        # Straight down (90) leaves look_at no horizontal direction to turn the camera by.
        if not 0 <= lo <= hi <= 85:
            raise ValueError(f"look_down_pitch_deg needs 0 <= min <= max <= 85, got "
                             f"{self.look_down_pitch_deg}")
        if not 0 <= self.p_look_down <= 1 or not 0 <= self.look_down_yaw_deg <= 180:
            raise ValueError(f"p_look_down must be in [0, 1] and look_down_yaw_deg in [0, 180], "
                             f"got {self.p_look_down}, {self.look_down_yaw_deg}")

    @classmethod
    def synth2(cls, **overrides) -> SynthConfig:
        """synth-2's rooms and sensor (what the v1 weights trained on): no people, occluders,
        shelves or carts, the basic artefacts, 0.9-4 m; ``overrides`` replace fields."""
        return cls(**{"tof": "basic", "n_people": (0, 0), "p_occluder": 0.0,
                      "n_shelves": (0, 0), "n_carts": (0, 0), "distance_m": (0.9, 4.0),
                      **overrides})


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """T_map_camera of an OpenCV camera at ``eye`` looking at ``target`` (map z up)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1) @ rot_z(roll)
    return make_T(R, eye)


@contextlib.contextmanager
def _quiet_native_output() -> Iterator[None]:
    """Silence pybullet's C-level prints (one warning per URDF link without inertia)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


def _quat(R: np.ndarray) -> list[float]:
    """Rotation matrix -> pybullet quaternion (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()


@dataclass(frozen=True)
class ArmJoint:
    body: int
    index: int  # pybullet's joint index in the body
    name: str  # the URDF's joint name (PROTOCOL.md ``joints`` keys)
    lower: float
    upper: float
    default: float  # the profile's pose


def movable_joints(joints: list[ArmJoint]) -> list[ArmJoint]:
    """The joints that move (a fixed or pinned joint has upper == lower)."""
    return [j for j in joints if j.upper > j.lower]


def arm_pose_within_limits(movable: list[ArmJoint], rng: np.random.Generator
                           ) -> dict[str, float]:
    """A pose drawn uniformly within the middle 90 % of each joint's URDF limits."""
    return {j.name: float(rng.uniform(j.lower, j.upper) * 0.9 + 0.05 * (j.lower + j.upper))
            for j in movable}


@dataclass(frozen=True)
class PersonDims:
    """A human's build in its own frame (x forward, y left, z up, origin on the floor between
    the feet), from a height and a girth factor with adult proportions: hips at 0.5 of the
    height, shoulders at 0.815, a head of 0.13 (as a sphere), arms of 0.42."""

    height: float
    girth: float = 1.0

    @property
    def s(self) -> float:  # lateral scale against a 1.75 m adult
        return self.height / 1.75 * self.girth

    @property
    def hip(self) -> float:
        return 0.5 * self.height

    @property
    def shoulder(self) -> float:
        return 0.815 * self.height

    @property
    def head_r(self) -> float:
        return 0.065 * self.height

    @property
    def arm_len(self) -> float:
        return 0.42 * self.height

    def shapes(self) -> dict[str, tuple[str, tuple[float, ...]]]:
        """Part -> (primitive, box half extents | cylinder (radius, length) | (radius,))."""
        s = self.s
        neck = self.height - 2 * self.head_r - self.shoulder + 0.03
        leg = ("box", (0.065 * s, 0.07 * s, self.hip / 2))
        arm = ("cylinder", (0.04 * s, self.arm_len))
        return {"leg_l": leg, "leg_r": leg,
                "torso": ("box", (0.11 * s, 0.18 * s, (self.shoulder - self.hip) / 2 + 0.02)),
                "arm_l": arm, "arm_r": arm, "neck": ("cylinder", (0.05 * s, neck)),
                "head": ("sphere", (self.head_r,))}


@dataclass
class Person:
    """A procedural human's bodies and its motion, per frame: position on the floor (map),
    heading, and the gait's swing angle (legs opposite, arms against the legs)."""

    bodies: dict[str, int]
    dims: PersonDims
    xy: np.ndarray  # (n, 2)
    heading: np.ndarray  # (n,)
    swing: np.ndarray  # (n,) rad

    def part_poses(self, k: int) -> dict[str, np.ndarray]:
        """T_map_part of each part's primitive (its centre, cylinders along their z) at k."""
        d, s = self.dims, self.dims.s
        T_person = make_T(rot_z(float(self.heading[k])), [*self.xy[k], 0.0])
        out = {}
        for side, sign in (("l", 1.0), ("r", -1.0)):
            a = sign * float(self.swing[k])  # a leg swings about the hip's lateral axis
            out[f"leg_{side}"] = (make_T(rot_y(a), [0.0, sign * 0.09 * s, d.hip])
                                  @ make_T(np.eye(3), [0.0, 0.0, -d.hip / 2]))
            # The arm on the same side swings against the leg, held a little off the body.
            R_arm = rot_y(-0.7 * a) @ rot_x(-sign * 0.08)
            out[f"arm_{side}"] = (make_T(R_arm, [0.0, sign * (0.18 + 0.045) * s,
                                                 d.shoulder - 0.03])
                                  @ make_T(np.eye(3), [0.0, 0.0, -d.arm_len / 2]))
        out["torso"] = make_T(np.eye(3), [0.0, 0.0, (d.hip + d.shoulder) / 2])
        neck = self.dims.shapes()["neck"][1][1]
        out["neck"] = make_T(np.eye(3), [0.0, 0.0, d.shoulder - 0.015 + neck / 2])
        out["head"] = make_T(np.eye(3), [0.01 * s, 0.0, d.height - d.head_r])
        return {name: T_person @ T for name, T in out.items()}


class Scene:
    """One pybullet world in DIRECT mode: a room, its objects, the robot, a camera."""

    def __init__(self, profile: RobotProfile, sensor: Sensor, cfg: SynthConfig) -> None:
        import pybullet as p
        import pybullet_data

        self.p = p
        with _quiet_native_output():
            self.cid = p.connect(p.DIRECT)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.cid)
        self.profile, self.sensor, self.cfg = profile, sensor, cfg
        self.bodies: list[int] = []
        # (body id, T_base_root, T_root_com) per part of the robot
        self.robot_parts: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.robot_joints: list[ArmJoint] = []  # the robot's revolute/prismatic joints
        # What each body is made of, for the time-of-flight model's albedo (ToFState.draw):
        # body -> (kind, group); bodies of one group share a draw. Unlisted: "scenery", alone.
        self.surface: dict[int, tuple[str, int]] = {}
        self.people: list[Person] = []  # posed per frame by set_people
        self.occluders: list[int] = []  # the bodies of add_occluder's occluder
        self.crowd: list[int] = []  # the bodies add_crowd set beside the robot
        self._render_setup()

    # -- camera model -------------------------------------------------------------------------
    def _render_setup(self) -> None:
        lut = self.sensor.lut
        finite = np.isfinite(lut).all(axis=-1)
        umax = float(np.abs(lut[..., 0][finite]).max()) * 1.02
        vmax = float(np.abs(lut[..., 1][finite]).max()) * 1.02
        # Render focal: the sensor's central pixel pitch, times the oversampling factor.
        h, w = lut.shape[:2]
        f_sensor = 1.0 / max(abs(float(lut[h // 2, w // 2 + 1, 0] - lut[h // 2, w // 2, 0])), 1e-9)
        f = f_sensor * self.cfg.oversample
        self.rw = int(math.ceil(2 * umax * f))
        self.rh = int(math.ceil(2 * vmax * f))
        self.tan_h = self.rw / (2 * f)
        self.tan_v = self.rh / (2 * f)
        self.near, self.far = 0.05, 20.0
        fov_v = math.degrees(2 * math.atan(self.tan_v))
        self.proj = self.p.computeProjectionMatrixFOV(fov_v, self.rw / self.rh, self.near, self.far)
        # Per sensor pixel: the nearest render pixel along its ray. TinyRenderer samples pixel
        # (col, row_from_bottom) at NDC (2 col / W - 1, 2 row_from_bottom / H - 1), not at
        # pixel centres; measured against an analytic floor (a half-pixel error shows as a
        # few millimetres of floor height at 3 m).
        u = np.where(finite, lut[..., 0], 0.0)
        v = np.where(finite, lut[..., 1], 0.0)
        cols = np.clip(np.round((u / self.tan_h + 1) * self.rw / 2), 0, self.rw - 1)
        rows = np.clip(np.round((v / self.tan_v + 1) * self.rh / 2 - 1), 0, self.rh - 1)
        self.sample_rows = rows.astype(np.int64)
        self.sample_cols = cols.astype(np.int64)
        self.ray_norm = np.sqrt(u * u + v * v + 1.0).astype(np.float32)
        self.lut_valid = finite

    # -- building -------------------------------------------------------------------------------
    def reset(self) -> None:
        self.p.resetSimulation(physicsClientId=self.cid)
        self.bodies, self.robot_parts, self.robot_joints = [], [], []
        self.surface, self.people, self.occluders, self.crowd = {}, [], [], []
        self.floor = self._load("plane.urdf")
        self.surface[self.floor] = ("room", self.floor)

    def _load(self, urdf: str, scale: float = 1.0) -> int:
        p = self.p
        with _quiet_native_output():
            if urdf.endswith(".sdf"):
                return p.loadSDF(urdf, globalScaling=scale, physicsClientId=self.cid)[0]
            return p.loadURDF(urdf, useFixedBase=True, globalScaling=scale,
                              physicsClientId=self.cid)

    def _com_offset(self, body: int) -> np.ndarray:
        """T_root_com: pybullet places a body by its base's centre of mass, URDF by its root."""
        pos, orn = self.p.getBasePositionAndOrientation(body, physicsClientId=self.cid)
        R = np.asarray(self.p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return make_T(R, pos)

    def place(self, body: int, T_map_root: np.ndarray, T_root_com: np.ndarray) -> None:
        T = T_map_root @ T_root_com
        self.p.resetBasePositionAndOrientation(body, T[:3, 3].tolist(), _quat(T[:3, :3]),
                                               physicsClientId=self.cid)

    def aabb(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for link in range(-1, self.p.getNumJoints(body, physicsClientId=self.cid)):
            a, b = self.p.getAABB(body, link, physicsClientId=self.cid)
            lo, hi = np.minimum(lo, a), np.maximum(hi, b)
        return lo, hi

    def add_on_floor(self, urdf: str, scale: float, xy: np.ndarray, yaw: float,
                     rng: np.random.Generator) -> int:
        """Load a model and stand it on the floor at ``xy`` (its lowest point at z = 0)."""
        body = self._load(urdf, scale)
        n = self.p.getNumJoints(body, physicsClientId=self.cid)
        for j in range(n):
            info = self.p.getJointInfo(body, j, physicsClientId=self.cid)
            lo, hi = info[8], info[9]
            if info[2] in (self.p.JOINT_REVOLUTE, self.p.JOINT_PRISMATIC):
                a = rng.uniform(lo, hi) if hi > lo else rng.uniform(-1.0, 1.0)
                self.p.resetJointState(body, j, a, physicsClientId=self.cid)
        T_root_com = self._com_offset(body)
        self.place(body, make_T(rot_z(yaw), [0, 0, 0]), T_root_com)
        lo, _ = self.aabb(body)
        self.place(body, make_T(rot_z(yaw), [xy[0], xy[1], -lo[2]]), T_root_com)
        self.bodies.append(body)
        return body

    def add_box(self, half: np.ndarray, center: np.ndarray, yaw: float,
                rgba: list[float] | None = None, kind: str = "scenery") -> int:
        p = self.p
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist(),
                                     physicsClientId=self.cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half.tolist(),
                                  rgbaColor=rgba or [0.7, 0.7, 0.7, 1], physicsClientId=self.cid)
        body = p.createMultiBody(0, col, vis, center.tolist(), _quat(rot_z(yaw)),
                                 physicsClientId=self.cid)
        self.bodies.append(body)
        self.surface[body] = (kind, body)
        return body

    def add_compound(self, boxes: list[tuple[np.ndarray, np.ndarray]],
                     cylinders: list[tuple[float, float, np.ndarray, np.ndarray]],
                     xy: np.ndarray, yaw: float) -> int:
        """One rendered body from boxes (half extents, centre) and cylinders (radius, length,
        centre, axis-defining rotation) in its own frame, standing at ``xy``: a shelf or a cart
        is one object to segmentation and costs one body. Visual only: nothing collides."""
        p = self.p
        types = [p.GEOM_BOX] * len(boxes) + [p.GEOM_CYLINDER] * len(cylinders)
        halves = [h.tolist() for h, _ in boxes] + [[0.0, 0.0, 0.0]] * len(cylinders)
        radii = [0.0] * len(boxes) + [r for r, _, _, _ in cylinders]
        lengths = [0.0] * len(boxes) + [n for _, n, _, _ in cylinders]
        pos = [c.tolist() for _, c in boxes] + [c.tolist() for _, _, c, _ in cylinders]
        orn = [[0.0, 0.0, 0.0, 1.0]] * len(boxes) + [_quat(R) for _, _, _, R in cylinders]
        vis = p.createVisualShapeArray(types, halfExtents=halves, radii=radii, lengths=lengths,
                                       visualFramePositions=pos, visualFrameOrientations=orn,
                                       physicsClientId=self.cid)
        body = p.createMultiBody(0, -1, vis, [float(xy[0]), float(xy[1]), 0.0],
                                 _quat(rot_z(yaw)), physicsClientId=self.cid)
        self.bodies.append(body)
        self.surface[body] = ("scenery", body)
        return body

    def add_person(self, dims: PersonDims, xy: np.ndarray, heading: np.ndarray,
                   swing: np.ndarray) -> Person:
        """A procedural human (see PersonDims) moving along ``xy`` (n, 2), posed at frame 0.
        Visual-only primitives, one body per limb: trousers, shirt and head are separate
        albedo groups (one draw each), as clothes and skin differ."""
        p = self.p
        bodies: dict[str, int] = {}
        for name, (shape, size) in dims.shapes().items():
            if shape == "box":
                vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(size),
                                          physicsClientId=self.cid)
            elif shape == "cylinder":
                vis = p.createVisualShape(p.GEOM_CYLINDER, radius=size[0], length=size[1],
                                          physicsClientId=self.cid)
            else:
                vis = p.createVisualShape(p.GEOM_SPHERE, radius=size[0],
                                          physicsClientId=self.cid)
            bodies[name] = p.createMultiBody(0, -1, vis, [0.0, 0.0, -10.0],
                                             physicsClientId=self.cid)
            self.bodies.append(bodies[name])
        group = {"leg": bodies["leg_l"], "torso": bodies["torso"], "arm": bodies["torso"],
                 "neck": bodies["head"], "head": bodies["head"]}
        for name, body in bodies.items():
            self.surface[body] = ("person", group[name.split("_")[0]])
        person = Person(bodies, dims, np.asarray(xy, dtype=np.float64),
                        np.asarray(heading, dtype=np.float64), np.asarray(swing, dtype=np.float64))
        self.people.append(person)
        self.set_person(person, 0)
        return person

    def set_person(self, person: Person, k: int) -> None:
        k = min(k, len(person.xy) - 1)
        for name, T in person.part_poses(k).items():
            self.p.resetBasePositionAndOrientation(person.bodies[name], T[:3, 3].tolist(),
                                                   _quat(T[:3, :3]), physicsClientId=self.cid)

    def set_people(self, k: int) -> None:
        """Every person at frame k of its motion (the last pose held past its end)."""
        for person in self.people:
            self.set_person(person, k)

    def add_cylinder(self, radius: float, height: float, xy: np.ndarray) -> int:
        p = self.p
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height,
                                     physicsClientId=self.cid)
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=height,
                                  physicsClientId=self.cid)
        body = p.createMultiBody(0, col, vis, [xy[0], xy[1], height / 2],
                                 physicsClientId=self.cid)
        self.bodies.append(body)
        return body

    def add_robot(self) -> None:
        for part in self.profile.parts:
            body = self._load(self.profile.resolve_urdf(part))
            movable = [j for j in range(self.p.getNumJoints(body, physicsClientId=self.cid))
                       if self.p.getJointInfo(body, j, physicsClientId=self.cid)[2]
                       != self.p.JOINT_FIXED]
            if len(part.joints) > len(movable):
                raise ValueError(f"{part.urdf}: {len(part.joints)} joint angles given, "
                                 f"{len(movable)} movable joints")
            for j, a in zip(movable, part.joints, strict=False):
                self.p.resetJointState(body, j, a, physicsClientId=self.cid)
            for k, j in enumerate(movable):
                info = self.p.getJointInfo(body, j, physicsClientId=self.cid)
                default = part.joints[k] if k < len(part.joints) else 0.0
                self.robot_joints.append(ArmJoint(body, j, info[1].decode(), float(info[8]),
                                                  float(info[9]), float(default)))
            T_base_root = make_T(rpy_to_R(*part.rpy), part.xyz)
            self.surface[body] = (f"robot{len(self.robot_parts)}", body)
            self.robot_parts.append((body, T_base_root, self._com_offset(body)))

    def set_joints(self, joints: dict[str, float]) -> None:
        for j in self.robot_joints:
            if j.name in joints:
                self.p.resetJointState(j.body, j.index, joints[j.name], physicsClientId=self.cid)

    def arm_path(self, rng: np.random.Generator, n_frames: int) -> list[dict[str, float]]:
        """Joint positions per frame: the profile's pose held, or (``arm="random"``) a move
        between two poses drawn within 90 % of the limits, eased in and out."""
        movable = movable_joints(self.robot_joints)
        if self.cfg.arm != "random":
            return [{j.name: j.default for j in movable}] * n_frames
        a, b = (arm_pose_within_limits(movable, rng) for _ in range(2))
        out = []
        for k in range(n_frames):
            s = 0.5 - 0.5 * np.cos(np.pi * k / max(n_frames - 1, 1))
            out.append({n: (1 - s) * a[n] + s * b[n] for n in a})
        return out

    def set_robot_pose(self, T_map_base: np.ndarray) -> None:
        for body, T_base_root, T_root_com in self.robot_parts:
            self.place(body, T_map_base @ T_base_root, T_root_com)

    @property
    def robot_ids(self) -> set[int]:
        return {b for b, _, _ in self.robot_parts}

    # -- rendering ------------------------------------------------------------------------------
    def render(self, T_map_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Radial distance (H,W) float32 metres (inf: nothing hit) and object ids (H,W)."""
        eye = T_map_camera[:3, 3]
        R = T_map_camera[:3, :3]
        view = self.p.computeViewMatrix(eye.tolist(), (eye + R[:, 2]).tolist(),
                                        (-R[:, 1]).tolist(), physicsClientId=self.cid)
        _, _, _, zbuf, seg = self.p.getCameraImage(
            self.rw, self.rh, view, self.proj, renderer=self.p.ER_TINY_RENDERER,
            physicsClientId=self.cid)
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(self.rh, self.rw)
        seg = np.asarray(seg, dtype=np.int64).reshape(self.rh, self.rw)
        z_eye = self.far * self.near / (self.far - (self.far - self.near) * zbuf)
        z = z_eye[self.sample_rows, self.sample_cols]
        ids = seg[self.sample_rows, self.sample_cols]
        dist = (z * self.ray_norm).astype(np.float32)
        dist[(ids < 0) | ~self.lut_valid | (z > self.far * 0.99)] = np.inf
        return dist, ids


@dataclass
class ToFState:
    """A sequence's draws for the full time-of-flight model: every body's albedo, the power
    gain, the range cut, and the random stream its per-pixel draws come from (its own, so that
    tof="full" changes nothing but the depth images)."""

    albedo: np.ndarray  # albedo by segmentation id + 1 (index 0: nothing hit)
    gain: float = 1.0
    range_cut_m: float = math.inf
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    @classmethod
    def uniform(cls, albedo: float = 0.5, n_ids: int = 1, **kw) -> ToFState:
        """Every body of the same albedo: for a caller without a scene (tests, a stand-in)."""
        return cls(np.full(n_ids + 1, albedo), **kw)

    @classmethod
    def draw(cls, scene: Scene, sensor: Sensor, cfg: SynthConfig,
             rng: np.random.Generator) -> ToFState:
        """The sequence's draws: gain and range cut first, then the albedos of the robot's
        parts, of the people, of everything else, each in body-id order, so that one more
        object in a room changes no robot's or person's albedo."""
        p, cid = scene.p, scene.cid
        gain = float(rng.uniform(*cfg.power_gain))
        cut = float(rng.uniform(*cfg.range_cut_frac)) * sensor.max_return_m
        ids = sorted(p.getBodyUniqueId(i, physicsClientId=cid)
                     for i in range(p.getNumBodies(physicsClientId=cid)))
        table = np.full(max(ids, default=0) + 2, 0.5)
        surface = {b: scene.surface.get(b, ("scenery", b)) for b in ids}
        order = {"robot": 0, "person": 1}
        drawn: dict[int, float] = {}
        for body in sorted(ids, key=lambda b: (order.get(surface[b][0].rstrip("0123456789"), 2),
                                               b)):
            kind, group = surface[body]
            if group not in drawn:
                if kind.startswith("robot"):
                    k = int(kind[5:])
                    parts = cfg.albedo_robot_parts
                    lo, hi = parts[k] if k < len(parts) else cfg.albedo
                else:
                    lo, hi = {"room": cfg.albedo_room, "person": cfg.albedo_people}.get(
                        kind, cfg.albedo)
                drawn[group] = float(rng.uniform(lo, hi))
            table[body + 1] = drawn[group]
        return cls(table, gain=gain, range_cut_m=cut, rng=rng)

    def albedo_of(self, ids: np.ndarray) -> np.ndarray:
        idx = np.asarray(ids, dtype=np.int64) + 1
        return self.albedo[np.clip(idx, 0, len(self.albedo) - 1)]


# Per LUT (by identity): its unit rays (3, H, W) float32 and its central pixel pitch.
_RAYS: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}


def _unit_rays(sensor: Sensor) -> tuple[np.ndarray, float]:
    """(3, H, W) unit ray directions of the sensor's pixels (camera frame, 0 without a ray;
    components first, as sums over them are then plain array adds) and the LUT's pitch at its
    centre (unit-plane units per pixel); cached, as every frame of a sensor shares them."""
    lut = sensor.lut
    hit = _RAYS.get(id(lut))
    if hit is None or hit[0] is not lut:
        table = np.nan_to_num(lut.astype(np.float64), nan=0.0)
        rays = np.concatenate([table, np.ones(table.shape[:2] + (1,))], axis=-1)
        rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        h, w = lut.shape[:2]
        pitch = abs(float(table[h // 2, min(w // 2 + 1, w - 1), 0] - table[h // 2, w // 2, 0]))
        if len(_RAYS) > 8:
            _RAYS.clear()
        hit = _RAYS[id(lut)] = (lut, np.ascontiguousarray(rays.transpose(2, 0, 1),
                                                          dtype=np.float32), pitch)
    return hit[1], hit[2]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel dot product of (3, H, W) vector images."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _tangent(P: np.ndarray, axis: int) -> np.ndarray:
    """Per pixel, the shorter of the forward and backward differences of points ``P``
    (3, H, W) along image axis ``axis`` (1: rows, 2: columns): across a depth edge one side
    jumps, the other stays on the surface, so edges do not tilt the normal."""
    D = np.diff(P, axis=axis)
    q = _dot(D, D)[None]
    n = D.shape[axis]

    def sl(a: np.ndarray, lo: int | None, hi: int | None) -> np.ndarray:
        idx = [slice(None)] * 3
        idx[axis] = slice(lo, hi)
        return a[tuple(idx)]

    T = np.empty_like(P)
    sl(T, 1, -1)[...] = np.where(sl(q, 0, n - 1) < sl(q, 1, None), sl(D, 0, n - 1),
                                 sl(D, 1, None))
    sl(T, 0, 1)[...] = sl(D, 0, 1)
    sl(T, -1, None)[...] = sl(D, -1, None)
    return T


def _box_sum(a: np.ndarray, r: int) -> np.ndarray:
    """Sum over the (2r+1)^2 window around each pixel (zeros beyond the border), (H, W, C),
    from one padded integral image."""
    h, w = a.shape[:2]
    k = 2 * r + 1
    c = np.zeros((h + k, w + k) + a.shape[2:])
    c[r + 1:r + 1 + h, r + 1:r + 1 + w] = a
    np.cumsum(c, axis=0, out=c)
    np.cumsum(c, axis=1, out=c)
    return c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]


def tof_power_and_multipath(dist: np.ndarray, sensor: Sensor, cfg: SynthConfig,
                            albedo: np.ndarray, gain: float = 1.0,
                            edge: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Relative returned power and multipath bias (m) per pixel from clean radial distances.

    Power: gain * (albedo / 0.5) * cos(incidence) * (2 m / D)^2, 1 for an albedo-0.5 surface
    facing the sensor at 2 m; the incidence from local normals of the distance image (the
    shorter of the two neighbour differences per axis, so depth edges do not tilt them).

    Multipath, an image-space stand-in for light that reaches a surface via another one: the
    mean of the points within ``multipath_window_px`` around a pixel, measured from the pixel
    along the window's normal (towards the camera) and divided by the window's size, says how
    much the surroundings bend towards the camera: 0 on a plane, > 0 in a concave corner (a
    floor meeting a wall, an inside corner), < 0 on a convex one. The bias grows with it up to
    ``multipath_max_m`` at a 90-degree corner, scaled by the surroundings' albedo (they are
    the secondary source). The normal is the window's (from its summed tangents), so a plane
    reads 0 however it is sampled. Pixels with a depth edge (``edge``) in the window get none:
    there the window mixes unrelated surfaces. It is computed at half resolution (it varies
    slowly) and repeated to full.
    """
    hit = np.isfinite(dist)
    d = np.where(hit, dist, 0.0).astype(np.float32)
    rays, pitch = _unit_rays(sensor)
    P = rays * d
    a, b = _tangent(P, 2), _tangent(P, 1)  # along x, along y
    n = np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                  a[0] * b[1] - a[1] * b[0]])
    n_len = np.sqrt(_dot(n, n))
    ok = hit & (n_len > 1e-12)
    n /= np.where(ok, n_len, 1.0)
    facing = -_dot(n, rays)  # cos(incidence), signed by the normal's orientation
    cos = np.where(ok, np.clip(np.abs(facing), 0.05, 1.0), 1.0)
    power = np.where(hit, gain * (albedo / 0.5) * cos * (2.0 / np.maximum(d, 0.05)) ** 2, 0.0)

    r = int(cfg.multipath_window_px) // 2  # at half resolution
    if cfg.multipath_max_m <= 0 or r <= 0:
        return power, np.zeros(d.shape)
    h, w = d.shape
    hit2 = hit[::2, ::2]
    P2 = P[:, ::2, ::2]
    # An edge anywhere in a 2x2 cell marks the half-resolution pixel (1-pixel edges are not
    # lost to the striding).
    e = np.zeros((h + h % 2, w + w % 2), dtype=bool)
    if edge is not None:
        e[:h, :w] = edge
    e2 = e[0::2, 0::2] | e[1::2, 0::2] | e[0::2, 1::2] | e[1::2, 1::2]
    # The window's plane: through its mean point, its normal from the window's summed
    # tangents. Points of one plane give 0 exactly, however the pixels sample it; a pixel's
    # own normal would not (the renderer's depth steps tilt it, and the window's mean lies
    # centimetres off the pixel on a floor seen at a grazing angle).
    stack = np.stack([*(P2 * hit2), albedo[::2, ::2] * hit2, hit2, e2,
                      *(a[:, ::2, ::2] * hit2), *(b[:, ::2, ::2] * hit2)], axis=-1,
                     dtype=np.float64)
    sums = _box_sum(stack, r).transpose(2, 0, 1)
    cnt = np.maximum(sums[4], 1.0)
    mean_p = sums[:3] / cnt
    sa, sb = sums[6:9], sums[9:12]
    n2 = np.stack([sa[1] * sb[2] - sa[2] * sb[1], sa[2] * sb[0] - sa[0] * sb[2],
                   sa[0] * sb[1] - sa[1] * sb[0]])
    n2 /= np.maximum(np.sqrt(_dot(n2, n2)), 1e-12)
    n2 *= np.where(_dot(n2, P2) > 0, -1.0, 1.0)  # towards the camera
    half_m = np.maximum(2 * r * pitch * d[::2, ::2], 1e-3)  # the window's half size, metres
    bend = _dot(mean_p - P2, n2) / half_m
    # A 90-degree corner's bend is about 0.25 at the corner itself (half the window on each
    # face): that is where the bias is full. Below 0.06 it is none: the renderer samples each
    # ray's depth from the nearest render pixel, which terraces a plane by millimetres, and
    # those terraces would otherwise read as faint corners all over a floor seen at a grazing
    # angle.
    bias2 = cfg.multipath_max_m * np.clip((bend - 0.06) / 0.19, 0.0, 1.0) \
        * np.clip(sums[3] / cnt / 0.5, 0.0, 1.0) * (sums[5] == 0)
    bias = np.repeat(np.repeat(bias2, 2, axis=0), 2, axis=1)[:h, :w]
    return power, np.where(ok, bias, 0.0)


def tof_artefacts(dist: np.ndarray, sensor: Sensor, cfg: SynthConfig,
                  rng: np.random.Generator, ids: np.ndarray | None = None,
                  state: ToFState | None = None) -> np.ndarray:
    """Clean radial distances (m, inf = no hit) -> what a ToF sensor reports, uint16 units.

    ``cfg.tof == "full"`` with a ``state`` (the sequence's albedos, gain, range cut) and the
    segmentation ``ids`` adds the returned-power model (tof_power_and_multipath): noise
    s0 + s_p / sqrt(P) instead of s0 + s2 D^2, no return below ``min_power`` (fading in up to
    twice that), saturation (0) above ``saturation_power``, the multipath bias, and the range
    fade past ``state.range_cut_m``. Its per-pixel draws come from ``state.rng``: ``rng`` is
    drawn from exactly as by the basic artefacts, so the rest of a sequence is unchanged.
    Without a state (the live renderer, any caller that has no scene) it is the basic model.
    """
    d = dist.astype(np.float64).copy()
    hit = np.isfinite(d)
    full = cfg.artefacts and cfg.tof == "full" and state is not None
    if cfg.artefacts:
        # Flying pixels: a pixel on a depth edge integrates both surfaces and reads in between.
        pad = np.pad(np.where(hit, d, 50.0), 1, mode="edge")
        h, w = d.shape
        neigh = np.stack([pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                          for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
        far_n = neigh.max(axis=0)
        near_n = neigh.min(axis=0)
        base = np.where(hit, d, 50.0)
        jump_far = (far_n - base) > cfg.edge_jump_m
        jump_near = (base - near_n) > cfg.edge_jump_m
        edge = hit & (jump_far | jump_near)
        fly = edge & (rng.random(d.shape) < cfg.p_flying)
        other = np.where(jump_far, far_n, near_n)
        lam = rng.random(d.shape)
        mixed = np.where(other < 49.0, lam * d + (1 - lam) * other, d)
        d = np.where(fly, mixed, d)
        if full:
            assert state is not None
            albedo = state.albedo_of(ids) if ids is not None else np.full(d.shape, 0.5)
            power, bias = tof_power_and_multipath(dist, sensor, cfg, albedo, state.gain, edge)
            d = d + bias
            # Phase noise falls with returned power (shot noise): sigma ~ 1 / sqrt(P).
            sigma = cfg.noise_sigma0_m + cfg.noise_sigma_power_m / np.sqrt(
                np.maximum(power, 1e-6))
            sigma = np.where(hit, np.minimum(sigma, 0.1), 0.0)
        else:
            # Range noise grows with distance (ToF phase noise falls with returned power).
            sigma = cfg.noise_sigma0_m + cfg.noise_sigma_per_m2 * np.where(hit, d, 0.0) ** 2
        d = d + rng.standard_normal(d.shape) * sigma
        # Dropouts: random pixels, and dark patches that return nothing.
        drop = rng.random(d.shape) < cfg.p_dropout
        yy, xx = np.mgrid[0:h, 0:w]
        for _ in range(rng.integers(cfg.n_dark_patches[0], cfg.n_dark_patches[1] + 1)):
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            ry, rx = rng.uniform(3, h / 10), rng.uniform(3, w / 10)
            drop |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1.0
        if full:
            assert state is not None
            u = state.rng.random(d.shape)
            # Too little light: no return, fading in between min_power and twice it.
            p_return = np.clip(power / max(cfg.min_power, 1e-12) - 1.0, 0.0, 1.0)
            drop |= hit & (u >= p_return)
            # Too much light: the pixel saturates, and HL2 marks it invalid.
            drop |= hit & (power > cfg.saturation_power)
            # The long-throw range fades out past the sequence's cut.
            fade = np.clip((dist - state.range_cut_m) / max(cfg.range_fade_m, 1e-6), 0.0, 1.0)
            drop |= hit & (state.rng.random(d.shape) < fade)
        d[drop] = np.inf
    d[~(d <= sensor.max_return_m)] = np.inf  # beyond the return range, or no hit: 0
    units = np.round(d / sensor.depth_unit_m)
    units[~np.isfinite(units)] = 0
    return np.clip(units, 0, np.iinfo(np.uint16).max).astype(np.uint16)


@dataclass
class SequencePlan:
    """Everything random about a sequence, drawn up front from its own seed."""

    T_map_world: np.ndarray
    robot_present: bool
    robot_poses: list[np.ndarray]  # true T_map_base per frame
    camera_poses: list[np.ndarray]  # T_map_camera per frame
    times: list[float]
    extra: dict = field(default_factory=dict)


def plan_sequence(rng: np.random.Generator, cfg: SynthConfig, profile: RobotProfile,
                  rate_hz: float, n_frames: int) -> SequencePlan:
    # The headset's world: y up, any heading, its origin where the headset app started (a
    # HoloLens anchors its world at the head's pose then): somewhere in the room, at head
    # height, so the floor lies below the world's origin.
    R_mw = rot_z(rng.uniform(-np.pi, np.pi)) @ R_zup_from_yup()
    t_mw = np.array([rng.uniform(-6, 6), rng.uniform(-6, 6), rng.uniform(-0.3, 0.3)])
    t_mw[2] += rng.uniform(1.2, 1.9)
    T_map_world = make_T(R_mw, t_mw)

    dt = 1.0 / rate_hz
    # One start time per sequence, then the sensor's rate. (synth-2 drew a new start for
    # every frame, so times jumped within a sequence; the draws stay, so that every later
    # draw of the sequence, and so every image, is as before.)
    starts = [float(rng.uniform(100, 10000)) for _ in range(n_frames)]
    times = [starts[0] + k * dt for k in range(n_frames)]
    # The robot drives: constant speed and turn rate over the (short) sequence.
    xy0 = rng.uniform(-1.5, 1.5, size=2)
    yaw0 = rng.uniform(-np.pi, np.pi)
    v = rng.uniform(*cfg.robot_speed_mps) * (rng.random() < 0.7)
    w = rng.uniform(-0.5, 0.5)
    robot_poses = []
    for k in range(n_frames):
        tk = k * dt
        yaw = yaw0 + w * tk
        if abs(w) > 1e-6:
            dx = v / w * (np.sin(yaw) - np.sin(yaw0))
            dy = -v / w * (np.cos(yaw) - np.cos(yaw0))
        else:
            dx, dy = v * tk * np.cos(yaw0), v * tk * np.sin(yaw0)
        robot_poses.append(make_T(rot_z(yaw), [xy0[0] + dx, xy0[1] + dy, 0.0]))

    # The headset walks around the robot at head height, looking roughly at it.
    r0 = rng.uniform(*cfg.distance_m)
    az0 = rng.uniform(-np.pi, np.pi)
    speed = rng.uniform(*cfg.walk_speed_mps) * rng.choice([-1, 1])
    dr = rng.uniform(-0.3, 0.3)
    height = rng.uniform(*cfg.head_height_m)
    partial = rng.random() < cfg.p_partial
    aim_sigma = cfg.partial_aim_sigma_m if partial else 0.2
    aim_offset = rng.normal(0, aim_sigma, size=3) * [1, 1, 0.5]
    # (pitch, turn off the robot), radians; drawn only where asked, so that sets rendered
    # without the option draw what they drew before it existed.
    look_down: tuple[float, float] | None = None
    if cfg.p_look_down > 0 and rng.random() < cfg.p_look_down:
        look_down = (np.radians(rng.uniform(*cfg.look_down_pitch_deg)),
                     np.radians(rng.uniform(-1, 1) * cfg.look_down_yaw_deg))
    center_base = profile.box_center_base
    camera_poses = []
    for k in range(n_frames):
        tk = k * dt
        r = float(np.clip(r0 + dr * tk, *cfg.distance_m))
        az = az0 + speed * tk / r
        c = robot_poses[k][:3, :3] @ center_base + robot_poses[k][:3, 3]
        eye = np.array([c[0] + r * np.cos(az), c[1] + r * np.sin(az),
                        height + 0.02 * np.sin(2 * np.pi * 1.8 * tk)])
        target = c + aim_offset + rng.normal(0, 0.05, size=3)
        if look_down is not None:  # the aim point above is drawn all the same: one stream
            pitch, yaw_off = look_down
            yaw = np.arctan2(c[1] - eye[1], c[0] - eye[0]) + yaw_off
            target = eye + np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                                     -np.sin(pitch)])
        if rng.random() < cfg.p_look_away:
            # Turn the head away: the robot leaves the field of view.
            away = rot_z(rng.uniform(np.pi / 2, 3 * np.pi / 2)) @ (target - eye)
            target = eye + away
        roll = np.radians(rng.normal(0, 3))
        camera_poses.append(look_at(eye, target, roll))
    # A sequence that looks down ignores the aim point, so it is not "partial".
    extra: dict = {"partial": bool(partial) and look_down is None}
    if look_down is not None:
        extra["look_down_deg"] = [round(float(np.degrees(a)), 2) for a in look_down]
    return SequencePlan(T_map_world=T_map_world, robot_present=rng.random() >= cfg.p_robot_absent,
                        robot_poses=robot_poses, camera_poses=camera_poses, times=times,
                        extra=extra)


def _free(xy: np.ndarray, keep_out: list[tuple[np.ndarray, float]], radius: float) -> bool:
    return all(np.linalg.norm(xy - c) > r + radius for c, r in keep_out)


@dataclass
class RoomStreams:
    """The random streams of synth-3's additions to a room, one per feature and none of them
    ``build_room``'s own: with every addition turned off the room is synth-2's. (What is
    placed first takes space that later objects then avoid: the occluder, placed before the
    furniture as it needs the room between the headset and the robot, moves the furniture.)"""

    objects: np.random.Generator  # shelves and carts
    people: np.random.Generator
    occluder: np.random.Generator
    crowd: np.random.Generator

    @classmethod
    def of(cls, seed: int, seq_index: int) -> RoomStreams:
        return cls(*(np.random.default_rng([seed, seq_index, k]) for k in (2, 3, 4, 5)))


def build_room(scene: Scene, plan: SequencePlan, rng: np.random.Generator,
               cfg: SynthConfig, extras: RoomStreams | None = None) -> dict:
    """Walls, furniture, clutter and distractor robots, kept off the robot's and camera's paths;
    with ``extras`` also synth-3's shelves, carts, people and occluder (render_sequence passes
    them; a caller without them, such as the live renderer, gets the synth-2 room)."""
    scene.reset()
    size = rng.uniform(*cfg.room_size_m, size=2)
    room_yaw = rng.uniform(-np.pi, np.pi)
    R_room = rot_z(room_yaw)
    height = rng.uniform(2.6, 4.0)
    for axis in (0, 1):
        for sign in (-1, 1):
            if rng.random() < 0.15:  # an open side: a hall continues there
                continue
            half = np.array([0.05, 0.05, height / 2])
            half[1 - axis] = size[1 - axis] / 2
            c = np.zeros(3)
            c[axis] = sign * size[axis] / 2
            c = R_room @ c
            c[2] = height / 2
            grey = float(rng.uniform(0.5, 0.9))
            scene.add_box(half, c, room_yaw, [grey, grey, grey, 1], kind="room")

    keep_out: list[tuple[np.ndarray, float]] = []
    for T in plan.robot_poses[:: max(1, len(plan.robot_poses) // 4)] + plan.robot_poses[-1:]:
        keep_out.append((T[:2, 3] + T[:2, :2] @ np.array([0.15, 0.0]), 0.85))
    for T in plan.camera_poses:
        keep_out.append((T[:2, 3], 0.45))
    n_reserved = len(keep_out)  # the robot's and the camera's paths; objects follow
    occluder = add_occluder(scene, plan, extras.occluder, cfg, keep_out, n_reserved) \
        if extras is not None else {}
    crowd = add_crowd(scene, plan, extras.crowd, cfg, keep_out, n_reserved) \
        if extras is not None else {}

    def spot(radius: float, near_robot: bool = False) -> np.ndarray | None:
        for _ in range(30):
            if near_robot:
                c = plan.robot_poses[0][:2, 3]
                a, r = rng.uniform(-np.pi, np.pi), rng.uniform(1.2, 4.5)
                xy = c + r * np.array([np.cos(a), np.sin(a)])
            else:
                xy = R_room[:2, :2] @ (rng.uniform(-0.5, 0.5, size=2) * (size - 2 * radius))
            if _free(xy, keep_out, radius):
                keep_out.append((xy, radius))
                return xy
        return None

    counts = {"furniture": 0, "distractors": 0, "boxes": 0}
    for _ in range(rng.integers(cfg.n_furniture[0], cfg.n_furniture[1] + 1)):
        urdf, (s0, s1) = FURNITURE[rng.integers(len(FURNITURE))]
        xy = spot(0.6, near_robot=rng.random() < 0.5)
        if xy is not None:
            scene.add_on_floor(urdf, rng.uniform(s0, s1), xy, rng.uniform(-np.pi, np.pi), rng)
            counts["furniture"] += 1
    for _ in range(rng.integers(cfg.n_distractors[0], cfg.n_distractors[1] + 1)):
        urdf, (s0, s1) = DISTRACTORS[rng.integers(len(DISTRACTORS))]
        xy = spot(0.7, near_robot=True)
        if xy is not None:
            scene.add_on_floor(urdf, rng.uniform(s0, s1), xy, rng.uniform(-np.pi, np.pi), rng)
            counts["distractors"] += 1
    for _ in range(rng.integers(cfg.n_boxes[0], cfg.n_boxes[1] + 1)):
        if rng.random() < 0.25:
            xy = spot(0.3, near_robot=rng.random() < 0.5)
            if xy is not None:
                scene.add_cylinder(rng.uniform(0.1, 0.3), rng.uniform(0.5, height), xy)
        else:
            half = np.array([rng.uniform(0.15, 0.8), rng.uniform(0.15, 0.5),
                             rng.uniform(0.1, 1.0)])
            xy = spot(float(np.hypot(half[0], half[1])), near_robot=rng.random() < 0.5)
            if xy is not None:
                col = [*rng.uniform(0.2, 0.9, size=3).tolist(), 1.0]
                scene.add_box(half, np.array([xy[0], xy[1], half[2]]),
                              rng.uniform(-np.pi, np.pi), col)
        counts["boxes"] += xy is not None
    if extras is not None:
        def room_xy(g: np.random.Generator, radius: float) -> np.ndarray:
            return R_room[:2, :2] @ (g.uniform(-0.5, 0.5, size=2) * (size - 2 * radius))

        counts.update(add_hall_objects(scene, extras.objects, cfg, keep_out, room_xy))
        counts.update(add_people(scene, plan, extras.people, cfg, keep_out, room_xy))
        counts.update(occluder)
        counts.update(crowd)
    if not plan.robot_present and cfg.p_decoy > 0 and rng.random() < cfg.p_decoy:
        add_decoy(scene, plan.robot_poses[0], rng)
        counts["decoys"] = 1
    if plan.robot_present:
        scene.add_robot()
    return counts


Boxes = list[tuple[np.ndarray, np.ndarray]]  # (half extents, centre) per box
Cylinders = list[tuple[float, float, np.ndarray, np.ndarray]]  # (radius, length, centre, R)
_ALONG_Y = rot_x(np.pi / 2)  # a cylinder (along z) turned to lie along y


def shelf_parts(g: np.random.Generator) -> tuple[Boxes, Cylinders, np.ndarray]:
    """Warehouse shelving in its own frame (x: depth, y: width, z up): side panels, maybe a
    back, 3-6 boards, some boxes stored on them. Returns the parts and (half depth, half
    width, height)."""
    w, dep, h, t = g.uniform(0.8, 2.0), g.uniform(0.35, 0.6), g.uniform(1.6, 2.4), \
        g.uniform(0.02, 0.04)
    boxes: Boxes = [(np.array([dep / 2, t / 2, h / 2]), np.array([0.0, y, h / 2]))
                    for y in (w / 2 - t / 2, -w / 2 + t / 2)]
    if g.random() < 0.5:
        boxes.append((np.array([t / 2, w / 2, h / 2]), np.array([-dep / 2 + t / 2, 0.0, h / 2])))
    levels = np.linspace(0.08, h - t / 2, int(g.integers(3, 7)))
    for z in levels:
        boxes.append((np.array([dep / 2, w / 2 - t, t / 2]), np.array([0.0, 0.0, z])))
    for z in levels[:-1]:  # stored goods, on some boards
        if g.random() < 0.5:
            half = np.array([g.uniform(0.08, dep / 2 - 0.01), g.uniform(0.08, w / 4),
                             g.uniform(0.05, 0.2)])
            y = g.uniform(-1, 1) * (w / 2 - t - half[1])
            boxes.append((half, np.array([dep / 2 - half[0], y, z + t / 2 + half[2]])))
    return boxes, [], np.array([dep / 2, w / 2, h])


def cart_parts(g: np.random.Generator) -> tuple[Boxes, Cylinders, np.ndarray]:
    """A trolley in its own frame: a tray on four thin legs with castors, maybe a lower shelf
    and a load, a push handle at the back (-x). Returns the parts and (half length, half
    width, height with the handle)."""
    ln, w, h = g.uniform(0.6, 1.1), g.uniform(0.4, 0.7), g.uniform(0.7, 1.0)
    boxes: Boxes = [(np.array([ln / 2, w / 2, 0.02]), np.array([0.0, 0.0, h - 0.02]))]
    if g.random() < 0.7:
        boxes.append((np.array([ln / 2, w / 2, 0.015]), np.array([0.0, 0.0, g.uniform(0.15, 0.3)])))
    if g.random() < 0.5:
        half = np.array([g.uniform(0.1, ln / 2), g.uniform(0.1, w / 2), g.uniform(0.05, 0.3)])
        boxes.append((half, np.array([0.0, 0.0, h + half[2]])))
    cyl: Cylinders = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (ln / 2 - 0.03), sy * (w / 2 - 0.03)
            cyl.append((0.015, h - 0.08, np.array([x, y, 0.08 + (h - 0.08) / 2]), np.eye(3)))
            cyl.append((0.04, 0.03, np.array([x, y, 0.04]), _ALONG_Y))  # a castor
    hh = g.uniform(0.2, 0.35)
    for sy in (-1, 1):
        cyl.append((0.012, hh, np.array([-ln / 2 + 0.015, sy * (w / 2 - 0.04), h + hh / 2]),
                    np.eye(3)))
    cyl.append((0.015, w - 0.06, np.array([-ln / 2 + 0.015, 0.0, h + hh]), _ALONG_Y))
    return boxes, cyl, np.array([ln / 2, w / 2, h + hh])


def table_parts(g: np.random.Generator) -> tuple[Boxes, Cylinders, np.ndarray]:
    """A work table: a top on four square legs. Returns the parts and (half length, half
    width, height)."""
    ln, w, h = g.uniform(1.0, 1.8), g.uniform(0.6, 0.9), g.uniform(0.7, 0.95)
    boxes: Boxes = [(np.array([ln / 2, w / 2, 0.02]), np.array([0.0, 0.0, h - 0.02]))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            boxes.append((np.array([0.025, 0.025, (h - 0.04) / 2]),
                          np.array([sx * (ln / 2 - 0.05), sy * (w / 2 - 0.05), (h - 0.04) / 2])))
    return boxes, [], np.array([ln / 2, w / 2, h])


def add_hall_objects(scene: Scene, g: np.random.Generator, cfg: SynthConfig,
                     keep_out: list[tuple[np.ndarray, float]],
                     room_xy: Callable[[np.random.Generator, float], np.ndarray]) -> dict:
    """Shelves (anywhere in the hall) and carts (half of them near the robot's path)."""
    counts: dict[str, int] = {}
    for name, (lo, hi), parts in (("shelves", cfg.n_shelves, shelf_parts),
                                  ("carts", cfg.n_carts, cart_parts)):
        if hi <= 0:
            continue
        counts[name] = 0
        for _ in range(int(g.integers(lo, hi + 1))):
            boxes, cyl, ext = parts(g)
            radius = float(np.hypot(ext[0], ext[1]))
            for _try in range(30):
                xy = room_xy(g, radius)
                if _free(xy, keep_out, radius):
                    keep_out.append((xy, radius))
                    scene.add_compound(boxes, cyl, xy, g.uniform(-np.pi, np.pi))
                    counts[name] += 1
                    break
    return counts


def _frame_times(scene: Scene, plan: SequencePlan) -> np.ndarray:
    """Seconds from a sequence's first frame to each of its frames."""
    return np.arange(len(plan.camera_poses), dtype=np.float64) / scene.sensor.rate_hz


def person_motion(g: np.random.Generator, start: np.ndarray, t: np.ndarray, walking: bool,
                  cfg: SynthConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xy (n, 2), heading (n,), gait swing (n,)) at times ``t`` (s from the first frame).
    Walking: an arc at constant speed and turn rate, legs swinging at a speed-dependent
    cadence. Standing: swaying a centimetre or two, looking around, shifting the arms."""
    h0 = g.uniform(-np.pi, np.pi)
    ph = g.uniform(0, 2 * np.pi, size=4)
    if walking:
        v, w = g.uniform(*cfg.person_speed_mps), g.normal(0, 0.2)
        heading = h0 + w * t
        if abs(w) > 1e-6:
            dx, dy = v / w * (np.sin(heading) - np.sin(h0)), -v / w * (np.cos(heading) - np.cos(h0))
        else:
            dx, dy = v * t * np.cos(h0), v * t * np.sin(h0)
        xy = start + np.stack([dx, dy], axis=1)
        swing = min(0.5, 0.2 + 0.2 * v) * np.sin(ph[0] + 2 * np.pi * (0.75 + 0.15 * v) * t)
    else:
        heading = h0 + 0.3 * np.sin(ph[0] + 2 * np.pi * 0.1 * t)
        sway = 0.02 * np.stack([np.sin(ph[1] + 2 * np.pi * 0.25 * t),
                                np.sin(ph[2] + 2 * np.pi * 0.2 * t)], axis=1)
        xy = start + sway
        swing = 0.08 * np.sin(ph[3] + 2 * np.pi * 0.3 * t)
    return xy, heading, swing


def add_people(scene: Scene, plan: SequencePlan, g: np.random.Generator, cfg: SynthConfig,
               keep_out: list[tuple[np.ndarray, float]],
               room_xy: Callable[[np.random.Generator, float], np.ndarray]) -> dict:
    """People on paths clear of the robot's, the headset's and every object's place: a third
    anywhere in the room, a third 1.1-3.5 m from the robot, a third ahead of the headset."""
    if cfg.n_people[1] <= 0:
        return {}
    # Seconds from the first frame at the sensor's rate (not plan.times: those are drawn
    # anew for every frame, so they do not step by the frame interval).
    t = _frame_times(scene, plan)
    mid = plan.camera_poses[len(plan.camera_poses) // 2]
    fwd = mid[:2, 2] / max(float(np.linalg.norm(mid[:2, 2])), 1e-9)
    placed = 0
    for _ in range(int(g.integers(cfg.n_people[0], cfg.n_people[1] + 1))):
        dims = PersonDims(float(g.uniform(*cfg.person_height_m)), float(g.uniform(0.85, 1.25)))
        walking = bool(g.random() < cfg.p_walking)
        mode = int(g.integers(3))
        for _try in range(30):
            if mode == 0:
                start = room_xy(g, 0.3)
            elif mode == 1:
                a, r = g.uniform(-np.pi, np.pi), g.uniform(1.1, 3.5)
                start = plan.robot_poses[0][:2, 3] + r * np.array([np.cos(a), np.sin(a)])
            else:
                start = mid[:2, 3] + fwd * g.uniform(1.0, 5.0) \
                    + np.array([-fwd[1], fwd[0]]) * g.uniform(-1.5, 1.5)
            xy, heading, swing = person_motion(g, start, t, walking, cfg)
            if all(_free(q, keep_out, 0.3) for q in xy):
                break
        else:
            continue
        scene.add_person(dims, xy, heading, swing)
        keep_out.extend((q, 0.3) for q in (xy[0], xy[len(xy) // 2], xy[-1]))
        placed += 1
    return {"people": placed}


OCCLUDERS = ("crate", "table", "person", "cart")


def add_occluder(scene: Scene, plan: SequencePlan, g: np.random.Generator, cfg: SynthConfig,
                 keep_out: list[tuple[np.ndarray, float]], n_reserved: int) -> dict:
    """With probability ``p_occluder``, something between the headset and the robot.

    Set on the middle frame's line of sight from the head to the robot's box centre, a
    fraction t of the way (0.2-0.85), turned broadside to it and moved sideways until its
    inner edge's shadow falls 5-35 cm beside the robot's centre: it hides one side of the
    robot but never the robot's centre in that frame, so the robot is never wholly hidden for
    the whole sequence. It is
    tall enough to reach into the sight lines to the robot's foot at that distance (else it
    would hide nothing), keeps 0.7 m plus its size off the robot's path (the robot's box
    reaches 0.74 m from its centre only at its corners) and 0.4 m plus its size off the
    headset's: closer than build_room's keep-out, and placed before any furniture, so that
    the space is there. ``scene.occluders`` lists its bodies.
    """
    if cfg.p_occluder <= 0:
        return {}
    if g.random() >= cfg.p_occluder:
        return {"occluder": "none"}
    k = len(plan.camera_poses) // 2
    eye = plan.camera_poses[k][:3, 3]
    centre_base = scene.profile.box_center_base
    centres = [T[:2, :2] @ centre_base[:2] + T[:2, 3] for T in plan.robot_poses]
    line = centres[min(k, len(centres) - 1)] - eye[:2]
    r = float(np.linalg.norm(line))
    u = line / max(r, 1e-9)
    lat = np.array([-u[1], u[0]])
    kind = OCCLUDERS[int(g.integers(len(OCCLUDERS)))]
    if kind == "person":
        dims = PersonDims(float(g.uniform(*cfg.person_height_m)), float(g.uniform(0.85, 1.25)))
        ext = np.array([0.15 * dims.s, 0.27 * dims.s, dims.height])
        boxes: Boxes = []
        cyl: Cylinders = []
    elif kind == "crate":
        half = np.array([g.uniform(0.2, 0.4), g.uniform(0.25, 0.6), g.uniform(0.3, 0.75)])
        boxes, cyl, ext = [(half, np.array([0.0, 0.0, half[2]]))], [], half * [1, 1, 2]
    else:
        boxes, cyl, ext = (table_parts if kind == "table" else cart_parts)(g)
        if kind == "cart":  # its parts' x runs along the cart: turn it broadside
            boxes = [(h[[1, 0, 2]], c[[1, 0, 2]]) for h, c in boxes]
            cyl = [(ra, ln, c[[1, 0, 2]], _swap_xy(R)) for ra, ln, c, R in cyl]
            ext = ext[[1, 0, 2]]
        elif ext[0] > ext[1]:
            boxes = [(h[[1, 0, 2]], c[[1, 0, 2]]) for h, c in boxes]
            ext = ext[[1, 0, 2]]
    radius = float(np.hypot(ext[0], ext[1]))
    t_min = max(0.2, 1.0 - (ext[2] - 0.15) / max(float(eye[2]), 1.0))
    if t_min >= 0.85:
        return {"occluder": "none"}
    for _try in range(25):
        t = g.uniform(t_min, 0.85)
        turn = g.normal(0, 0.15)  # broadside: its y (width) across the line, give or take
        half_across = ext[1] * abs(np.cos(turn)) + ext[0] * abs(np.sin(turn))
        # Its inner edge's shadow falls 5-35 cm beside the robot's centre (at the robot's
        # distance): most of one side hidden, the centre seen.
        off = g.choice([-1.0, 1.0]) * (half_across + t * g.uniform(0.05, 0.35))
        xy = eye[:2] + u * t * r + lat * off
        if (all(np.linalg.norm(xy - c) > 0.7 + radius for c in centres)
                and all(np.linalg.norm(xy - T[:2, 3]) > 0.4 + radius for T in plan.camera_poses)
                and _free(xy, keep_out[n_reserved:], radius)):
            break
    else:
        return {"occluder": "none"}
    yaw = float(np.arctan2(u[1], u[0]) + turn)  # its x along the line of sight
    keep_out.append((xy, radius))
    if kind == "person":
        times = _frame_times(scene, plan)
        xy_k, _, swing = person_motion(g, xy, times, False, cfg)
        # Facing the headset or away from it, as people stand near a working robot.
        heading = np.full(len(times), yaw + (np.pi if g.random() < 0.5 else 0.0))
        person = scene.add_person(dims, xy_k, heading + g.normal(0, 0.3), swing)
        scene.occluders.extend(person.bodies.values())
    else:
        scene.occluders.append(scene.add_compound(boxes, cyl, xy, yaw))
    return {"occluder": kind}


def plant_parts(g: np.random.Generator) -> tuple[Boxes, Cylinders, np.ndarray]:
    """A potted plant in its own frame: a pot, a few stems and 20-60 leaves (thin discs at
    any angle), the sparse, ragged outline real offices put beside everything. Returns the
    parts and (half x, half y, height)."""
    pot_r, pot_h = g.uniform(0.1, 0.25), g.uniform(0.2, 0.45)
    height = g.uniform(0.6, 1.8)
    crown = g.uniform(0.2, 0.5)  # radius of the foliage
    cyl: Cylinders = [(pot_r, pot_h, np.array([0.0, 0.0, pot_h / 2]), np.eye(3))]
    for _ in range(int(g.integers(2, 6))):
        top = np.array([*g.uniform(-0.6, 0.6, 2) * crown, g.uniform(0.5, 1.0) * height])
        base = np.array([0.0, 0.0, pot_h])
        axis = top - base
        length = float(np.linalg.norm(axis))
        cyl.append((0.01, length, (base + top) / 2, _R_z_to(axis / length)))
    for _ in range(int(g.integers(20, 61))):
        z = g.uniform(pot_h + 0.1 * (height - pot_h), height)
        rr = crown * g.uniform(0.2, 1.0) * np.sqrt(max(0.05, 1.0 - ((z - 0.7 * height)
                                                                    / height) ** 2))
        a = g.uniform(-np.pi, np.pi)
        c = np.array([rr * np.cos(a), rr * np.sin(a), z])
        cyl.append((g.uniform(0.04, 0.12), 0.004, c,
                    rot_z(g.uniform(-np.pi, np.pi)) @ rot_x(g.uniform(-1.2, 1.2))))
    return [], cyl, np.array([crown, crown, height])


def _R_z_to(d: np.ndarray) -> np.ndarray:
    """A rotation taking z to the unit vector ``d`` (a cylinder along z turned along d)."""
    return rot_z(float(np.arctan2(d[1], d[0]))) @ rot_y(float(np.arccos(np.clip(d[2], -1, 1))))


CROWD = ("crate", "cabinet", "pole", "table", "cart", "shelf", "plant", "person")


def add_crowd(scene: Scene, plan: SequencePlan, g: np.random.Generator, cfg: SynthConfig,
              keep_out: list[tuple[np.ndarray, float]], n_reserved: int) -> dict:
    """With probability ``p_crowded``, 1-4 things right beside the robot (``CROWD``).

    Each stands off one side of the robot's box at the sequence's first pose (front, back,
    left or right, anywhere along it), ``crowd_gap_m`` from it, turned square to it give or
    take 10 degrees, and is kept only if its footprint meets none of the robot's boxes over
    the sequence, keeps 0.4 m plus its size off the headset's path, and is clear of the
    occluder. Placed after the occluder and before the furniture, inside the robot's own
    keep-out, which the rest of the room still respects.
    """
    if cfg.p_crowded <= 0:
        return {}
    if g.random() >= cfg.p_crowded:
        return {"crowd": []}
    prof = scene.profile
    c_base, half_box = prof.box_center_base[:2], np.asarray(prof.box_size[:2]) / 2
    robot_boxes = np.array([box_from_T(T_map_base, prof.box_center_base, prof.box_size)
                            for T_map_base in plan.robot_poses])
    T0 = plan.robot_poses[0]
    yaw0 = yaw_of(T0)
    placed: list[str] = []
    times = _frame_times(scene, plan)
    for _ in range(int(g.integers(cfg.n_crowd[0], cfg.n_crowd[1] + 1))):
        kind = CROWD[int(g.integers(len(CROWD)))]
        dims = None
        if kind == "person":
            dims = PersonDims(float(g.uniform(*cfg.person_height_m)),
                              float(g.uniform(0.85, 1.25)))
            # Its footprint grown by 8 cm: a standing person sways and turns a little.
            parts: tuple[Boxes, Cylinders, np.ndarray] = (
                [], [], np.array([0.15 * dims.s + 0.08, 0.27 * dims.s + 0.08, dims.height]))
        elif kind in ("crate", "cabinet"):
            tall = kind == "cabinet"
            half = np.array([g.uniform(0.2, 0.5), g.uniform(0.2, 0.6),
                             g.uniform(0.5, 1.0) if tall else g.uniform(0.15, 0.5)])
            parts = ([(half, np.array([0.0, 0.0, half[2]]))], [], half * [1, 1, 2])
        elif kind == "pole":
            r, h = g.uniform(0.04, 0.25), g.uniform(0.6, 2.2)
            parts = ([], [(r, h, np.array([0.0, 0.0, h / 2]), np.eye(3))],
                     np.array([r, r, h]))
        else:
            parts = {"table": table_parts, "cart": cart_parts, "shelf": shelf_parts,
                     "plant": plant_parts}[kind](g)
        boxes, cyl, ext = parts
        radius = float(np.hypot(ext[0], ext[1]))
        for _try in range(20):
            side = int(g.integers(4))  # 0 front (+x), 1 back, 2 left (+y), 3 right
            axis, sign = side // 2, 1.0 - 2.0 * (side % 2)
            turn = float(g.integers(2)) * np.pi / 2 + g.normal(0, np.radians(10))
            # Its half extents along the base's x and y, turned as it stands.
            c, s = abs(np.cos(turn)), abs(np.sin(turn))
            half = np.array([c * ext[0] + s * ext[1], s * ext[0] + c * ext[1]])
            p = c_base.copy()
            p[axis] += sign * (half_box[axis] + g.uniform(*cfg.crowd_gap_m) + half[axis])
            p[1 - axis] += g.uniform(-1, 1) * (half_box[1 - axis] + 0.5 * half[1 - axis])
            xy = T0[:2, :2] @ p + T0[:2, 3]
            yaw = yaw0 + turn
            mine = np.array([[xy[0], xy[1], 0.0, 2 * ext[0], 2 * ext[1], 1.0, yaw]])
            if (bev_intersection_pairs(np.repeat(mine, len(robot_boxes), 0), robot_boxes)
                    .max() <= 1e-9
                    and all(np.linalg.norm(xy - T[:2, 3]) > 0.4 + radius
                            for T in plan.camera_poses)
                    and _free(xy, keep_out[n_reserved:], radius)):
                break
        else:
            continue
        keep_out.append((xy, radius))
        if dims is not None:
            xy_k, heading, swing = person_motion(g, xy, times, False, cfg)
            person = scene.add_person(dims, xy_k, heading - heading[0] + yaw, swing)
            scene.crowd.extend(person.bodies.values())
        else:
            scene.crowd.append(scene.add_compound(boxes, cyl, xy, yaw))
        placed.append(kind)
    return {"crowd": placed}


def _swap_xy(R: np.ndarray) -> np.ndarray:
    """A part's rotation after its frame's x and y axes are swapped (a mirror both sides)."""
    S = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return S @ R @ S


def add_decoy(scene: Scene, T_map_base: np.ndarray, rng: np.random.Generator) -> None:
    """Something robot-like at the robot's (empty) place: the hardest negatives there are."""
    xy, yaw = T_map_base[:2, 3], yaw_of(T_map_base[:3, :3])
    kind = rng.integers(3)
    if kind == 2:  # another robot, the Husky without its arm and the iiwa alone most often
        pick = rng.integers(3)
        k = _DECOY_ROBOTS[pick] if pick < 2 else rng.integers(len(DISTRACTORS))
        urdf, (s0, s1) = DISTRACTORS[k]
        scene.add_on_floor(urdf, rng.uniform(s0, s1), xy, yaw + rng.normal(0, 0.3), rng)
        return
    # A cabinet or crate about the robot's box (l, w, h scaled 0.7 to 1.3)
    half = np.asarray(scene.profile.box_size) / 2 * rng.uniform(0.7, 1.3, size=3)
    if kind == 1:
        half[2] *= rng.uniform(0.3, 0.6)  # low, with a box or post standing on top
    col = [*rng.uniform(0.2, 0.9, size=3).tolist(), 1.0]
    scene.add_box(half, np.array([xy[0], xy[1], half[2]]), yaw, col)
    if kind == 1:
        top = np.array([rng.uniform(0.05, 0.25), rng.uniform(0.05, 0.25),
                        rng.uniform(0.15, 0.45)])
        off = rot_z(yaw)[:2, :2] @ (rng.uniform(-0.5, 0.5, size=2) * (half[:2] - top[:2]))
        scene.add_box(top, np.array([xy[0] + off[0], xy[1] + off[1], 2 * half[2] + top[2]]),
                      yaw + rng.uniform(-0.5, 0.5), col)


def render_sequence(
    scene: Scene, seq_index: int, seed: int, n_frames: int, first_frame: int,
) -> Iterator[tuple[DepthFrame, Label]]:
    """Render one sequence; yields (frame, label) in frame order."""
    cfg, sensor, profile = scene.cfg, scene.sensor, scene.profile
    rng = np.random.default_rng([seed, seq_index])
    plan = plan_sequence(rng, cfg, profile, sensor.rate_hz, n_frames)
    counts = build_room(scene, plan, rng, cfg, RoomStreams.of(seed, seq_index))
    # Its own stream, so that sets rendered with the arm held are unchanged by this option.
    arm = scene.arm_path(np.random.default_rng([seed, seq_index, 1]), n_frames)
    tof = ToFState.draw(scene, sensor, cfg, np.random.default_rng([seed, seq_index, 5])) \
        if cfg.artefacts and cfg.tof == "full" else None
    T_world_map = inv_T(plan.T_map_world)
    sequence = f"s{seed}-{seq_index:05d}"
    for k in range(n_frames):
        T_map_base = plan.robot_poses[k]
        if plan.robot_present:
            scene.set_robot_pose(T_map_base)
            scene.set_joints(arm[k])
        scene.set_people(k)
        dist, ids = scene.render(plan.camera_poses[k])
        depth = tof_artefacts(dist, sensor, cfg, rng, ids=ids, state=tof)
        robot_mask = np.isin(ids, list(scene.robot_ids)) if plan.robot_present else \
            np.zeros(ids.shape, dtype=bool)
        measured = depth.astype(np.float64) * sensor.depth_unit_m
        visible = int(np.sum(robot_mask & (depth > 0) & (measured >= sensor.min_m)
                             & (measured <= sensor.max_m)))
        # Localisation noise: what the robot reports, not where it is.
        noise = make_T(rot_z(np.radians(rng.normal(0, cfg.loc_sigma_yaw_deg))),
                       [*rng.normal(0, cfg.loc_sigma_m, size=2), 0.0])
        T_map_base_reported = T_map_base @ noise
        T_world_camera = T_world_map @ plan.camera_poses[k]
        frame = DepthFrame(id=f"{first_frame + k:06d}", T_world_camera=T_world_camera,
                           t=plan.times[k], sequence=sequence, depth=depth,
                           T_map_base=T_map_base_reported, robot_mask=robot_mask)
        truth = {"T_map_world": plan.T_map_world.reshape(16).tolist(),
                 "T_map_base": T_map_base.reshape(16).tolist()}
        extra = {"visible_points": visible, "truth": truth, "scene": counts, **plan.extra}
        if plan.robot_present:
            extra["joints"] = arm[k]
        if scene.people:  # where each person stands (map x, y) and faces, this frame
            extra["people"] = [[float(q.xy[min(k, len(q.xy) - 1), 0]),
                                float(q.xy[min(k, len(q.xy) - 1), 1]),
                                float(q.heading[min(k, len(q.heading) - 1)])]
                               for q in scene.people]
        if plan.robot_present and visible > 0:
            label = Label(LABELLED, [RobotLabel.from_pose(T_world_map @ T_map_base, profile)],
                          source="synthetic", extra=extra)
        else:
            label = Label(NO_ROBOT, [], source="synthetic", extra=extra)
        yield frame, label


# -- the generator: sequences over worker processes -------------------------------------------
_worker_scene: Scene | None = None


def make_sensor(preset: str, lut: str | Path | None = None, lens_jitter_deg: float = 0.0,
                seed: int = 0) -> Sensor:
    """The preset's sensor, its LUT replaced by a real one (``lut``: a (H,W,2) .npy) and/or
    jittered: focal scale and principal point moved by about ``lens_jitter_deg`` degrees, as
    one device's lens differs from another's (about 1 degree on HoloLens 2)."""
    sens = Sensor.from_preset(preset)
    if lut is None and lens_jitter_deg <= 0:
        return sens
    table = sens.lut if lut is None else np.load(lut).astype(np.float32)
    if lens_jitter_deg > 0:
        rng = np.random.default_rng([seed, 2])
        t = np.tan(np.radians(lens_jitter_deg))
        scale = 1.0 + rng.normal(0, t / max(float(np.nanmax(np.abs(table[..., 0]))), 1e-3))
        table = table * scale + rng.normal(0, t, size=2).astype(np.float32)
    # No longer the preset's lens: a client must send this LUT, not the preset's name.
    return replace(sens, lut=table.astype(np.float32), preset=None)


def _worker_init(robot: str, sensor_preset: str, cfg_dict: dict,
                 lens: tuple[str | None, float, int] = (None, 0.0, 0)) -> None:
    global _worker_scene
    cfg = SynthConfig(**cfg_dict)
    _worker_scene = Scene(load_profile(robot), make_sensor(sensor_preset, *lens), cfg)


def _worker_run(job: tuple[Path, int, int, int, int]) -> int:
    root, seq_index, seed, n, first = job
    assert _worker_scene is not None
    ds = Dataset(root)
    for frame, label in render_sequence(_worker_scene, seq_index, seed, n, first):
        ds.write_frame(frame)
        ds.write_label(frame.id, label)
    return n


def generate(out: str | Path, frames: int, seed: int, robot: str = "husky_iiwa",
             sensor: str = "hl2_longthrow", workers: int = 1, cfg: SynthConfig | None = None,
             progress: Callable[[int], None] | None = None, lut: str | Path | None = None,
             lens_jitter_deg: float = 0.0) -> dict:
    """Render ``frames`` frames into a new dataset at ``out``; returns a summary.

    The output depends only on (frames, seed, robot, sensor, cfg), never on ``workers``:
    each sequence draws from its own seed and writes its own frame numbers.
    """
    cfg = cfg or SynthConfig()
    profile = load_profile(robot)
    lens = (str(lut) if lut is not None else None, float(lens_jitter_deg), seed)
    sens = make_sensor(sensor, *lens)
    out = Path(out)
    if (out / "frames").exists() and any((out / "frames").iterdir()):
        raise FileExistsError(f"{out} already holds frames; choose a new directory")
    gen_meta = {"name": "robocal synth", "version": GENERATOR_VERSION, "seed": seed,
                "frames": frames, "robot": profile.name, "sensor": sensor,
                "config": asdict(cfg), "lut": lens[0], "lens_jitter_deg": lens[1]}
    Dataset.create(out, sens, profile, world_up=(0.0, 1.0, 0.0), generator=gen_meta)
    per = cfg.frames_per_sequence
    jobs = [(out, s, seed, min(per, frames - s * per), s * per)
            for s in range(math.ceil(frames / per))]
    t0 = time.perf_counter()
    done = 0
    if workers <= 1:
        _worker_init(robot, sensor, asdict(cfg), lens)
        for job in jobs:
            done += _worker_run(job)
            if progress:
                progress(job[3])
    else:
        ctx = mp.get_context("spawn")  # pybullet state must not be forked
        with ctx.Pool(workers, initializer=_worker_init,
                      initargs=(robot, sensor, asdict(cfg), lens)) as pool:
            for n in pool.imap_unordered(_worker_run, jobs):
                done += n
                if progress:
                    progress(n)
    elapsed = time.perf_counter() - t0
    return {"frames": done, "seconds": elapsed, "frames_per_s": done / max(elapsed, 1e-9),
            "out": str(out)}
