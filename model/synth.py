"""Synthetic HoloLens depth of a robot in randomised rooms, rendered with pybullet on the CPU.

Each *sequence* is one room, one headset session and one stretch of the robot's driving:
the map frame is the simulation frame (z up), the headset's world frame has its own anchor
(y up, unrelated to the map), and every frame carries what a real headset plus ROS would send
(depth, T_world_camera, T_map_base with localisation noise) and its ground truth.

Rendering goes through the sensor's LUT: a finer pinhole image covering the LUT's field of
view is rendered, then sampled along each pixel's own ray, so a distorted lens is honoured.
Time-of-flight artefacts follow: range noise growing with distance, flying pixels at depth
edges, dropouts, 0 for no return, values beyond the range limits left in.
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

from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import inv_T, make_T, rot_z, rpy_to_R, yaw_of
from robocal.geometry.upright import R_zup_from_yup
from robocal.model.dataset import LABELLED, NO_ROBOT, Dataset, DepthFrame, Label, RobotLabel
from robocal.model.profiles import RobotProfile, load_profile

# synth-2: the headset world's origin lies in the room (synth-1: up to 28 m away); the
# detector's view (points and boxes in the upright frame) is the same for both.
GENERATOR_VERSION = "synth-2"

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
    distance_m: tuple[float, float] = (0.9, 4.0)  # headset to robot box centre, horizontal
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
        self.floor = self._load("plane.urdf")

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
                rgba: list[float] | None = None) -> int:
        p = self.p
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist(),
                                     physicsClientId=self.cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half.tolist(),
                                  rgbaColor=rgba or [0.7, 0.7, 0.7, 1], physicsClientId=self.cid)
        body = p.createMultiBody(0, col, vis, center.tolist(), _quat(rot_z(yaw)),
                                 physicsClientId=self.cid)
        self.bodies.append(body)
        return body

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
            self.robot_parts.append((body, T_base_root, self._com_offset(body)))

    def set_joints(self, joints: dict[str, float]) -> None:
        for j in self.robot_joints:
            if j.name in joints:
                self.p.resetJointState(j.body, j.index, joints[j.name], physicsClientId=self.cid)

    def arm_path(self, rng: np.random.Generator, n_frames: int) -> list[dict[str, float]]:
        """Joint positions per frame: the profile's pose held, or (``arm="random"``) a move
        between two poses drawn within 90 % of the limits, eased in and out."""
        movable = [j for j in self.robot_joints if j.upper > j.lower]
        if self.cfg.arm != "random":
            return [{j.name: j.default for j in movable}] * n_frames
        a, b = ({j.name: float(rng.uniform(j.lower, j.upper) * 0.9
                               + 0.05 * (j.lower + j.upper)) for j in movable} for _ in range(2))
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


def tof_artefacts(dist: np.ndarray, sensor: Sensor, cfg: SynthConfig,
                  rng: np.random.Generator) -> np.ndarray:
    """Clean radial distances (m, inf = no hit) -> what a ToF sensor reports, uint16 units."""
    d = dist.astype(np.float64).copy()
    hit = np.isfinite(d)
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
    times = [float(rng.uniform(100, 10000)) + k * dt for k in range(n_frames)]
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
    aim_sigma = 0.7 if partial else 0.2
    aim_offset = rng.normal(0, aim_sigma, size=3) * [1, 1, 0.5]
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
        if rng.random() < cfg.p_look_away:
            # Turn the head away: the robot leaves the field of view.
            away = rot_z(rng.uniform(np.pi / 2, 3 * np.pi / 2)) @ (target - eye)
            target = eye + away
        roll = np.radians(rng.normal(0, 3))
        camera_poses.append(look_at(eye, target, roll))
    return SequencePlan(T_map_world=T_map_world, robot_present=rng.random() >= cfg.p_robot_absent,
                        robot_poses=robot_poses, camera_poses=camera_poses, times=times,
                        extra={"partial": bool(partial)})


def _free(xy: np.ndarray, keep_out: list[tuple[np.ndarray, float]], radius: float) -> bool:
    return all(np.linalg.norm(xy - c) > r + radius for c, r in keep_out)


def build_room(scene: Scene, plan: SequencePlan, rng: np.random.Generator,
               cfg: SynthConfig) -> dict:
    """Walls, furniture, clutter and distractor robots, kept off the robot's and camera's paths."""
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
            scene.add_box(half, c, room_yaw, [grey, grey, grey, 1])

    keep_out: list[tuple[np.ndarray, float]] = []
    for T in plan.robot_poses[:: max(1, len(plan.robot_poses) // 4)] + plan.robot_poses[-1:]:
        keep_out.append((T[:2, 3] + T[:2, :2] @ np.array([0.15, 0.0]), 0.85))
    for T in plan.camera_poses:
        keep_out.append((T[:2, 3], 0.45))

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
    if not plan.robot_present and cfg.p_decoy > 0 and rng.random() < cfg.p_decoy:
        add_decoy(scene, plan.robot_poses[0], rng)
        counts["decoys"] = 1
    if plan.robot_present:
        scene.add_robot()
    return counts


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
    counts = build_room(scene, plan, rng, cfg)
    # Its own stream, so that sets rendered with the arm held are unchanged by this option.
    arm = scene.arm_path(np.random.default_rng([seed, seq_index, 1]), n_frames)
    T_world_map = inv_T(plan.T_map_world)
    sequence = f"s{seed}-{seq_index:05d}"
    for k in range(n_frames):
        T_map_base = plan.robot_poses[k]
        if plan.robot_present:
            scene.set_robot_pose(T_map_base)
            scene.set_joints(arm[k])
        dist, ids = scene.render(plan.camera_poses[k])
        depth = tof_artefacts(dist, sensor, cfg, rng)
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
