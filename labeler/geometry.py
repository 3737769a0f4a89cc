"""The 3-click box: three corners of the robot's base in, the robot's box out (pure numpy).

The seed paper's labeling tool: the user picks 3 corners of the base; the 4th corner and the
base plane follow; every point is projected onto the plane; the points inside the base
rectangle are the robot; the highest of them below a height threshold (a ceiling or a hanging
lamp is not the robot) is the box height; the centre sits on the plane's normal through the
rectangle's centre at half that height.

Conventions (docs/labeling.md; ROBOT.md for frames and boxes):

- The corners may be clicked in any order. The right-angle corner is the click whose two
  edges are closest to perpendicular; the rectangle is the best-fitting one (the two edges
  are made exactly perpendicular symmetrically, so neither click is trusted over the other).
- Base z is the plane's normal, oriented towards ``world_up``. Clicks are noisy and floors are
  level, so a plane within ``snap_deg`` of level is taken as level (z = world_up exactly):
  the detector's boxes are yaw-only in the upright frame.
- Base x (the robot's length) runs along the rectangle's longer side (``length_is_longer``;
  False for a robot wider than long). Its sign, the robot's front, is the one closer to
  ``front`` (a world direction: the detector's proposal, the previous frame's label), else the
  end facing ``viewpoint`` (the headset), else a fixed world direction: never the click order.
  ``turn_box`` turns the result by quarter turns (the tool's ``f`` key flips it).
- ``T_world_base``'s origin is on the plane under the robot, where the robot profile puts the
  base origin relative to the box: ``center_base`` is the box centre in the base frame (the
  profile's; only its x, y are used, z is the measured half height). With center_base = 0 the
  origin is the rectangle's centre.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from robocal.geometry.transforms import make_T
from robocal.geometry.upright import unit_up

ArrayLike = np.ndarray | Sequence[float] | Sequence[Sequence[float]]


@dataclass(frozen=True)
class GeometryConfig:
    max_height_m: float = 2.5  # points higher above the base plane are not the robot
    min_height_m: float = 0.05  # the robot's top must clear the floor's noise
    min_edge_m: float = 0.05  # two clicks closer than this are the same corner
    max_angle_error_deg: float = 20.0  # the corner's angle may be this far from 90 degrees
    snap_deg: float = 5.0  # a base plane this close to level is taken as level
    max_tilt_deg: float = 30.0  # a steeper base plane is refused: not a floor


DEFAULT_CONFIG = GeometryConfig()


@dataclass
class CornerBox:
    """The box the 3 clicks give, world frame."""

    T_world_base: np.ndarray  # (4,4): x = the robot's front, z = the plane normal
    size: np.ndarray  # (3,) length along base x, width along base y, height
    center: np.ndarray  # (3,) box centre
    corners: np.ndarray  # (4,3) the base rectangle on the plane, in base-frame order
    #                      front-left, back-left, back-right, front-right (as box_corners)
    corner_index: int  # which click (0, 1, 2) was the right-angle corner
    n_points: int  # points inside the box (the robot's, floor excluded)
    tilt_deg: float  # angle between the clicked plane and world_up (before snapping)
    snapped: bool  # whether the plane was taken as level


def _as_points(corners: ArrayLike) -> np.ndarray:
    c = np.asarray(corners, dtype=np.float64)
    if c.shape != (3, 3):
        raise ValueError(f"give exactly 3 corners of 3 coordinates each, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("a corner has NaN or infinite coordinates")
    return c


def right_angle_corner(corners: ArrayLike, cfg: GeometryConfig = DEFAULT_CONFIG
                       ) -> tuple[int, float]:
    """-> (index of the click whose two edges are closest to perpendicular, its angle in
    degrees). Raises ValueError for repeated or collinear clicks, with what to do instead."""
    c = _as_points(corners)
    for i in range(3):
        for j in range(i + 1, 3):
            d = float(np.linalg.norm(c[i] - c[j]))
            if d < cfg.min_edge_m:
                raise ValueError(
                    f"clicks {i + 1} and {j + 1} are the same corner ({d * 100:.1f} cm apart, "
                    f"under {cfg.min_edge_m * 100:.0f} cm): click three different corners")
    angles = []
    for k in range(3):
        a, b = c[(k + 1) % 3] - c[k], c[(k + 2) % 3] - c[k]
        cos = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
        angles.append(float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
    k = int(np.argmin([abs(a - 90.0) for a in angles]))
    if max(angles) > 180.0 - 1.0 or min(angles) < 1.0:
        raise ValueError("the 3 clicks lie on a line: click 3 corners of the base rectangle "
                         "(one corner and its two neighbours)")
    if abs(angles[k] - 90.0) > cfg.max_angle_error_deg:
        raise ValueError(
            f"the 3 clicks make no right angle (the closest is {angles[k]:.0f} degrees at "
            f"click {k + 1}, more than {cfg.max_angle_error_deg:.0f} from 90): click a corner "
            "of the base and its two neighbouring corners")
    return k, angles[k]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _in_plane(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    return v - np.dot(v, n) * n


def _fallback_reference(n: np.ndarray) -> np.ndarray:
    """A fixed world direction in the plane: the world axis most nearly horizontal."""
    axis = np.eye(3)[int(np.argmin(np.abs(n)))]
    return _in_plane(axis, n)


def box_from_corners(points: np.ndarray, corners: ArrayLike,
                     world_up: Sequence[float] = (0.0, 1.0, 0.0), *,
                     front: ArrayLike | None = None, viewpoint: ArrayLike | None = None,
                     center_base: ArrayLike = (0.0, 0.0, 0.0), length_is_longer: bool = True,
                     cfg: GeometryConfig = DEFAULT_CONFIG) -> CornerBox:
    """The robot's box from 3 corners of its base (world frame) and the frame's cloud.

    points: (N,3) the frame's cloud in the world frame. corners: (3,3) the clicked corners in
    any order. See the module docstring for front/viewpoint/center_base. Raises ValueError
    (with what to do) for repeated, collinear or steep clicks and an empty rectangle.
    """
    c = _as_points(corners)
    up = unit_up(world_up)
    k, _ = right_angle_corner(c, cfg)
    v0, p, q = c[k], c[(k + 1) % 3], c[(k + 2) % 3]
    e1, e2 = p - v0, q - v0

    n = _unit(np.cross(e1, e2))
    if np.dot(n, up) < 0:
        n = -n
    tilt = float(np.degrees(np.arccos(np.clip(np.dot(n, up), -1.0, 1.0))))
    if tilt > cfg.max_tilt_deg:
        raise ValueError(f"the 3 clicks make a plane {tilt:.0f} degrees from level (at most "
                         f"{cfg.max_tilt_deg:.0f}): click the corners where the base meets "
                         "the floor")
    snapped = tilt <= cfg.snap_deg
    if snapped:
        n = up
    origin_plane = c.mean(axis=0)  # the plane passes through the clicks' mean
    v0 = v0 - np.dot(v0 - origin_plane, n) * n
    e1, e2 = _in_plane(e1, n), _in_plane(e2, n)

    # The closest pair of perpendicular directions to the two edges, symmetrically: the
    # bisector and anti-bisector of the edges' directions are perpendicular, and rotating them
    # by 45 degrees gives it (exact when the edges already are perpendicular).
    a, b = _unit(e1), _unit(e2)
    s, d = _unit(a + b), _unit(a - b)
    u, v = (s + d) / np.sqrt(2.0), (s - d) / np.sqrt(2.0)
    len_u, len_v = float(np.dot(e1, u)), float(np.dot(e2, v))
    mid = v0 + (len_u * u + len_v * v) / 2.0

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    rel = pts - mid
    h = rel @ n
    inside = (np.abs(rel @ u) <= len_u / 2) & (np.abs(rel @ v) <= len_v / 2)
    robot = inside & (h < cfg.max_height_m)
    height = float(h[robot].max()) if robot.any() else 0.0
    if height < cfg.min_height_m:
        raise ValueError(f"no point inside the rectangle stands {cfg.min_height_m * 100:.0f} cm "
                         f"to {cfg.max_height_m:.1f} m above its plane: click the corners of "
                         "the robot's base, on the floor")
    n_points = int((robot & (h >= cfg.min_height_m)).sum())

    long_axis, long_len, short_len = (u, len_u, len_v) if len_u >= len_v else (v, len_v, len_u)
    if length_is_longer:
        x_axis, length, width = long_axis, long_len, short_len
    else:
        x_axis, length, width = np.cross(n, long_axis), short_len, long_len
    ref = None
    for hint in (front, None if viewpoint is None else
                 np.asarray(viewpoint, dtype=np.float64) - mid):
        if hint is not None:
            r = _in_plane(np.asarray(hint, dtype=np.float64).reshape(3), n)
            if np.linalg.norm(r) > 1e-9:
                ref = r
                break
    if ref is None:
        ref = _fallback_reference(n)
    if np.dot(x_axis, ref) < 0:
        x_axis = -x_axis
    R = np.stack([x_axis, np.cross(n, x_axis), n], axis=1)

    size = np.array([length, width, height])
    cb = np.asarray(center_base, dtype=np.float64)
    T = make_T(R, mid - R @ np.array([cb[0], cb[1], 0.0]))
    footprint = _footprint(mid, R, length, width)
    return CornerBox(T_world_base=T, size=size, center=mid + n * height / 2,
                     corners=footprint, corner_index=k, n_points=n_points, tilt_deg=tilt,
                     snapped=snapped)


def _footprint(mid: np.ndarray, R: np.ndarray, length: float, width: float) -> np.ndarray:
    """(4,3) rectangle corners in base-frame order: front-left, back-left, back-right,
    front-right (robocal.geometry.boxes.box_corners' bottom face)."""
    xy = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * np.array([length / 2, width / 2])
    return mid + xy @ R[:, :2].T


def box_outline(T_world_base: np.ndarray, size: ArrayLike, center: ArrayLike) -> np.ndarray:
    """(8,3) corners of a robot box in the world: the bottom face in box_corners' order, then
    the top face. The box's axes are the base's; its centre is ``center``."""
    R = np.asarray(T_world_base, dtype=np.float64)[:3, :3]
    sz = np.asarray(size, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)
    bottom = _footprint(c - R[:, 2] * sz[2] / 2, R, sz[0], sz[1])
    return np.concatenate([bottom, bottom + R[:, 2] * sz[2]])


def turn_box(T_world_base: np.ndarray, size: ArrayLike, center: ArrayLike,
             quarter_turns: int) -> tuple[np.ndarray, np.ndarray]:
    """The same box with its front turned by quarter turns about base z (2: flipped front).

    The box stays where it is; the base origin keeps its place relative to the box in the
    turned base frame (the profile's offset), and length and width swap on odd turns.
    -> (T_world_base, size).
    """
    T = np.asarray(T_world_base, dtype=np.float64)
    sz = np.asarray(size, dtype=np.float64).copy()
    c = np.asarray(center, dtype=np.float64)
    k = int(quarter_turns) % 4
    R = T[:3, :3]
    center_base = R.T @ (c - T[:3, 3])
    # Exact quarter turns (no cos(pi/2) = 6e-17): two flips give back the same matrix.
    cos, sin = ((1, 0), (0, 1), (-1, 0), (0, -1))[k]
    R2 = R @ np.array([[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]], dtype=np.float64)
    if k % 2:
        sz[[0, 1]] = sz[[1, 0]]
    return make_T(R2, c - R2 @ center_base), sz
