"""The gravity-aligned (upright) frame that detection runs in.

``upright`` (U): origin at the camera centre, z along ``world_up``, y the camera's optical axis
made horizontal, x = y x z (the camera's right, for a level camera). It is the analogue of
VoteNet's upright depth coordinates on SUN RGB-D. Only yaw is left for the detector to find,
because the headset tracks gravity and the robot stands on the floor.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from robocal.geometry.boxes import box_from_T
from robocal.geometry.transforms import inv_T, make_T, transform_points

HOLOLENS_WORLD_UP = (0.0, 1.0, 0.0)
# Without T_world_camera the world is the camera frame, whose y points down (OpenCV).
CAMERA_WORLD_UP = (0.0, -1.0, 0.0)


def unit_up(world_up: Sequence[float]) -> np.ndarray:
    up = np.asarray(world_up, dtype=np.float64)
    n = np.linalg.norm(up)
    if up.shape != (3,) or not np.isfinite(n) or n < 1e-6:
        raise ValueError(f"world_up must be a non-zero 3-vector, got {list(world_up)}")
    return up / n


def T_world_upright(T_world_camera: np.ndarray, world_up: Sequence[float]) -> np.ndarray:
    """The upright frame's pose in the world, (4,4).

    Its y axis is the optical axis made horizontal, so the scene in front of the camera lies
    at +y whatever the camera's roll or mounting (the detector is trained that way). Within
    ~17 degrees of looking straight down or up, the optical axis says little about heading;
    there the camera's x axis (made horizontal) takes over, as y = up x right.
    """
    z = unit_up(world_up)
    R_wc = T_world_camera[:3, :3]
    fwd = R_wc[:, 2] - np.dot(R_wc[:, 2], z) * z
    if np.linalg.norm(fwd) > 0.3:
        y = fwd / np.linalg.norm(fwd)
    else:
        right = R_wc[:, 0] - np.dot(R_wc[:, 0], z) * z
        y = np.cross(z, right / np.linalg.norm(right))
    x = np.cross(y, z)
    return make_T(np.stack([x, y, z], axis=1), T_world_camera[:3, 3])


def detection_to_world(T_world_upright: np.ndarray, T_upright_base: np.ndarray,
                       center_upright: np.ndarray, size: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A detection in the upright frame -> the robot's base pose and box centre in the world.

    T_world_upright: (4,4) the frame the detector ran in (``T_world_upright()``).
    T_upright_base:  (4,4) the detected base pose in it.
    center_upright:  (3,) the box centre in it (``box[:3]``).
    size:            (3,) the box's full extents; a rigid map leaves them as they are, so they
                     are only checked here, and taken so that a call reads like its inverse.
    Returns (T_world_base (4,4), center_world (3,)), float64.
    """
    if np.shape(size) != (3,):
        raise ValueError(f"size must be a 3-vector, got shape {np.shape(size)}")
    T_world_base = T_world_upright @ T_upright_base
    center_world = T_world_upright[:3, :3] @ np.asarray(center_upright)[:3] + T_world_upright[:3, 3]
    return T_world_base, center_world


def label_to_upright(T_world_upright: np.ndarray, T_world_base: np.ndarray,
                     center_world: np.ndarray, size: np.ndarray) -> np.ndarray:
    """A labelled robot in the world -> its (7,) box in the upright frame (the inverse).

    T_world_base: (4,4) the labelled base pose; center_world: (3,) its box centre; size: (3,)
    its full extents. The box's yaw is the base's yaw in the upright frame and its centre the
    labelled centre (not the profile's), so a label whose box is off the profile's keeps it.
    Returns ``[cx, cy, cz, l, w, h, yaw]``, float64.
    """
    T_upright_world = inv_T(T_world_upright)
    box = box_from_T(T_upright_world @ T_world_base, np.zeros(3), size)
    box[:3] = transform_points(T_upright_world, np.asarray(center_world)[None])[0]
    return box


def R_zup_from_yup() -> np.ndarray:
    """Rotation taking y-up coordinates (HoloLens world) to z-up (ROS): x->x, y->z, z->-y."""
    return np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
