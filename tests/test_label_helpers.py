"""Shared by the labeling tests: robot scenes with a known box, small datasets of them.

No tests here. Scenes are sampled on the robot's box (top face included, so the highest
robot point is the box's top), the floor around it, a wall, a ceiling and a lamp hanging over
the robot; frames are stored as camera-frame point clouds, as a points-sending client's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import inv_T, make_T, rot_z, transform_points
from robocal.geometry.upright import R_zup_from_yup
from robocal.model.dataset import Dataset, Frame
from robocal.model.profiles import load_profile

# husky_iiwa's box in its base frame (ROBOT.md).
BOX_MIN = np.array([-0.50, -0.35, 0.0])
BOX_MAX = np.array([0.81, 0.35, 1.24])
CENTER_BASE = (BOX_MIN + BOX_MAX) / 2
SIZE = BOX_MAX - BOX_MIN
FLOOR_Y = -1.6  # HoloLens: the world's origin is where the head was, 1.6 m above the floor


def truth_pose(yaw: float, origin=(2.0, FLOOR_Y, 3.5), up: str = "y") -> np.ndarray:
    """T_world_base of a robot standing on the floor, its x at ``yaw`` about up."""
    R_w_zup = R_zup_from_yup().T if up == "y" else np.eye(3)  # z-up base -> world
    return make_T(R_w_zup @ rot_z(yaw), origin)


def base_corners(T: np.ndarray) -> np.ndarray:
    """(4,3) bottom corners of the box in the world: front-left, back-left, back-right,
    front-right (robocal.geometry.boxes.box_corners' order)."""
    xy = [(BOX_MAX[0], BOX_MAX[1]), (BOX_MIN[0], BOX_MAX[1]), (BOX_MIN[0], BOX_MIN[1]),
          (BOX_MAX[0], BOX_MIN[1])]
    return transform_points(T, np.array([[x, y, 0.0] for x, y in xy]))


def truth_center(T: np.ndarray) -> np.ndarray:
    return transform_points(T, CENTER_BASE[None])[0]


def scene(T: np.ndarray, seed: int = 0, n: int = 6000) -> np.ndarray:
    """World-frame cloud (about 2.5 n points): the robot's box surfaces and its 4 bottom
    corners, the floor around it, a wall, a ceiling at 3 m and a lamp at 2.7 m over it."""
    rng = np.random.default_rng(seed)
    faces = []
    for axis in range(3):
        for side in (BOX_MIN, BOX_MAX):
            p = rng.uniform(BOX_MIN, BOX_MAX, (n // 6, 3))
            p[:, axis] = side[axis]
            faces.append(p)
    robot = np.concatenate(faces + [np.array([[x, y, 0.0] for x in (BOX_MIN[0], BOX_MAX[0])
                                               for y in (BOX_MIN[1], BOX_MAX[1])])])
    floor = rng.uniform([-4, -4, 0], [4, 4, 0], (n, 3))
    floor = floor[~((floor[:, 0] > BOX_MIN[0]) & (floor[:, 0] < BOX_MAX[0])
                    & (floor[:, 1] > BOX_MIN[1]) & (floor[:, 1] < BOX_MAX[1]))]
    wall = np.column_stack([rng.uniform(-4, 4, n // 4), np.full(n // 4, 4.0),
                            rng.uniform(0, 3, n // 4)])
    ceiling = rng.uniform([-4, -4, 3.0], [4, 4, 3.0], (n // 4, 3))
    lamp = rng.uniform([0.0, -0.1, 2.7], [0.3, 0.1, 2.75], (200, 3))
    return transform_points(T, np.concatenate([robot, floor, wall, ceiling, lamp]))


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """T_world_camera of an OpenCV camera (x right, y down, z forward) at eye."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, up)
    r = r / np.linalg.norm(r)
    return make_T(np.stack([r, np.cross(f, r), f], axis=1), eye)


@dataclass
class Truth:
    fid: str
    T_world_base: np.ndarray
    T_world_camera: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return truth_center(self.T_world_base)

    @property
    def corners(self) -> np.ndarray:
        return base_corners(self.T_world_base)


def headset_pose(T_world_base: np.ndarray, view_deg: float, dist: float = 2.6) -> np.ndarray:
    """A headset 1.6 m above the floor, ``dist`` from the box centre, at ``view_deg`` from
    the robot's front (0: straight ahead of it), looking at the box centre."""
    a = np.radians(view_deg)
    eye_base = np.array([CENTER_BASE[0] + dist * np.cos(a), dist * np.sin(a), 1.6])
    eye = transform_points(T_world_base, eye_base[None])[0]
    return look_at(eye, truth_center(T_world_base))


def make_dataset(root: Path, frames: list[tuple[float, float]], n: int = 6000,
                 seed: int = 0) -> list[Truth]:
    """A points dataset: one frame per (robot yaw, headset view angle), unlabelled.
    -> each frame's truth."""
    ds = Dataset.create(root, Sensor.from_preset("hl2_longthrow"), load_profile("husky_iiwa"),
                        generator={"tests": "label"})
    truths = []
    for i, (yaw, view) in enumerate(frames):
        T_wb = truth_pose(yaw, origin=(0.3 * i, FLOOR_Y, -2.5))
        T_wc = headset_pose(T_wb, view)
        pts = transform_points(inv_T(T_wc), scene(T_wb, seed=seed + i, n=n))
        fid = f"{i:06d}"
        ds.write_frame(Frame(id=fid, T_world_camera=T_wc, t=float(i), sequence="seq0",
                             points=pts.astype(np.float32)))
        truths.append(Truth(fid, T_wb, T_wc))
    return truths
