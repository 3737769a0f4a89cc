"""How far an estimated T_map_world is from the truth.

Three numbers, because one would mislead:

- ``at_robot_m``: where it matters, at the robot. A point p of the world (the robot's base,
  where the truth puts it) lands at ``T_est @ p`` instead of ``T_true @ p``; the distance
  between the two is the error a user sees when the robot's map is drawn over the robot.
- ``at_origin_m``: the raw difference of the translations, i.e. the same error at the
  headset world's origin. That origin is wherever the headset started tracking, tens of
  metres away in the synthetic data, where every 0.1 degree of yaw is several centimetres:
  large even when the calibration is good where the robot is.
- ``angle_deg``: the angle of the rotation between the two (geodesic), degrees.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from robocal.geometry.transforms import inv_T, rotation_angle_deg


@dataclass(frozen=True)
class PoseError:
    at_robot_m: float
    at_origin_m: float
    angle_deg: float

    def within(self, max_m: float, max_deg: float) -> bool:
        return self.at_robot_m <= max_m and self.angle_deg <= max_deg


def point_error(T_est: np.ndarray, T_true: np.ndarray, p_map: np.ndarray) -> float:
    """||T_est @ p - T_true @ p|| for the world point p that the truth maps to ``p_map``."""
    p_world = inv_T(T_true) @ np.append(np.asarray(p_map, dtype=np.float64), 1.0)
    return float(np.linalg.norm((T_est @ p_world)[:3] - np.asarray(p_map, dtype=np.float64)))


def calibration_error(T_est: np.ndarray, T_true: np.ndarray, robot_in_map: np.ndarray
                      ) -> PoseError:
    """The error of T_map_world ``T_est`` against ``T_true``, at the robot's true position
    (map frame), at the world's origin, and in rotation."""
    return PoseError(
        at_robot_m=point_error(T_est, T_true, robot_in_map),
        at_origin_m=float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])),
        angle_deg=rotation_angle_deg(T_est[:3, :3].T @ T_true[:3, :3]),
    )


def worst_point_error(T_est: np.ndarray, T_true: np.ndarray,
                      points_map: Iterable[np.ndarray]) -> float:
    """The largest error at any of the points (the robot's positions over a session)."""
    return max((point_error(T_est, T_true, p) for p in points_map), default=float("nan"))
