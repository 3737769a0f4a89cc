"""Training-time augmentation of an upright cloud and its boxes, as in the seed paper.

Each transform maps points and boxes together, so the set of points inside each box is
unchanged (tests/test_augment.py checks exactly that). Boxes are (K,7) ``[c, size, yaw]``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from robocal.geometry.transforms import rot_z, wrap_angle

if TYPE_CHECKING:
    from robocal.model.profiles import RobotProfile


def flip_x(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror x -> -x (about the y-z plane). Yaw becomes 180 deg - yaw, as the paper writes.

    A mirror is a valid augmentation only because the robot is symmetric about its own x-z
    plane; for a profile that is not, ``for_profile`` turns the flips off.
    """
    p, b = points.copy(), boxes.copy()
    p[:, 0] = -p[:, 0]
    b[:, 0] = -b[:, 0]
    b[:, 6] = wrap_angle(np.pi - b[:, 6])
    return p, b


def flip_y(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror y -> -y (about the x-z plane). Yaw becomes -yaw."""
    p, b = points.copy(), boxes.copy()
    p[:, 1] = -p[:, 1]
    b[:, 1] = -b[:, 1]
    b[:, 6] = wrap_angle(-b[:, 6])
    return p, b


def rotate_z(points: np.ndarray, boxes: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate everything by ``angle`` about the up axis through the origin."""
    R = rot_z(angle).astype(points.dtype)
    p = points.copy()
    p[:, :3] = points[:, :3] @ R.T
    b = boxes.copy()
    b[:, :3] = boxes[:, :3] @ R.T.astype(boxes.dtype)
    b[:, 6] = wrap_angle(boxes[:, 6] + angle)
    return p, b


def scale(points: np.ndarray, boxes: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Scale everything by ``s`` about the origin (centres and sizes alike)."""
    p = points.copy()
    p[:, :3] *= s
    b = boxes.copy()
    b[:, :6] *= s
    return p, b


def subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly ``n`` points: a random subset, or all of them plus random repeats if fewer."""
    m = len(points)
    if m == 0:
        raise ValueError("cannot subsample an empty cloud")
    if m >= n:
        idx = rng.choice(m, n, replace=False)
    else:
        idx = np.concatenate([np.arange(m), rng.choice(m, n - m, replace=True)])
    return points[idx]


@dataclass
class AugmentConfig:
    flip_x: float = 0.5  # probability
    flip_y: float = 0.5
    rotate_deg: float = 30.0  # uniform in [-rotate_deg, +rotate_deg], as VoteNet on SUN RGB-D
    scale_min: float = 0.9
    scale_max: float = 1.1


def for_profile(cfg: AugmentConfig, profile: RobotProfile) -> tuple[AugmentConfig, str | None]:
    """``cfg`` with its flips off where the profile's robot is not symmetric about its x-z
    plane (``robot_model.mirror_symmetric``), and why (None: unchanged)."""
    from robocal.model.robot_model import mirror_symmetric

    if (cfg.flip_x or cfg.flip_y) and mirror_symmetric(profile) is False:
        return replace(cfg, flip_x=0.0, flip_y=0.0), (
            f"flips off: {profile.name!r} is not symmetric about its base's x-z plane, and a "
            "mirrored robot would be one that does not exist")
    return cfg, None


def augment(
    points: np.ndarray, boxes: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's three augmentations (flips, rotation about up, scaling), randomly drawn."""
    if rng.random() < cfg.flip_x:
        points, boxes = flip_x(points, boxes)
    if rng.random() < cfg.flip_y:
        points, boxes = flip_y(points, boxes)
    if cfg.rotate_deg > 0:
        points, boxes = rotate_z(points, boxes, np.radians(rng.uniform(-1, 1) * cfg.rotate_deg))
    if cfg.scale_max > cfg.scale_min:
        points, boxes = scale(points, boxes, rng.uniform(cfg.scale_min, cfg.scale_max))
    return points, boxes
