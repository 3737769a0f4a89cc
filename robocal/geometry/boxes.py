"""Oriented robot boxes in an upright (z-up) frame, their IoU, NMS, and T_frame_base.

A box is a (7,) array ``[cx, cy, cz, l, w, h, yaw]``: centre, full sizes along base x, base y
and up (ROBOT.md), and the yaw of base x about +z, counter-clockwise from the frame's x axis.
Only yaw rotates a box: the frame it lives in is gravity-aligned.
"""

from __future__ import annotations

import numpy as np

from robocal.geometry.transforms import make_T, rot_z, wrap_angle, yaw_of


def box_corners(box: np.ndarray) -> np.ndarray:
    """(7,) box -> (8, 3) corners: bottom face CCW from (+l/2, +w/2), then the top face."""
    cx, cy, cz, l, w, h, yaw = box
    x = np.array([1, -1, -1, 1]) * l / 2
    y = np.array([1, 1, -1, -1]) * w / 2
    c, s = np.cos(yaw), np.sin(yaw)
    xy = np.stack([c * x - s * y + cx, s * x + c * y + cy], axis=1)
    bottom = np.column_stack([xy, np.full(4, cz - h / 2)])
    top = np.column_stack([xy, np.full(4, cz + h / 2)])
    return np.concatenate([bottom, top])


def _clip_polygon(subject: list[np.ndarray], a: np.ndarray, b: np.ndarray) -> list[np.ndarray]:
    """Sutherland-Hodgman: keep the part of a polygon left of the directed edge a -> b."""

    def side(p: np.ndarray) -> float:
        return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

    out: list[np.ndarray] = []
    n = len(subject)
    for i in range(n):
        p, q = subject[i], subject[(i + 1) % n]
        sp, sq = side(p), side(q)
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            t = sp / (sp - sq)
            out.append(p + t * (q - p))
    return out


def polygon_area(poly: list[np.ndarray] | np.ndarray) -> float:
    """Shoelace area of a simple polygon given as (K, 2) vertices in order."""
    if len(poly) < 3:
        return 0.0
    p = np.asarray(poly)
    x, y = p[:, 0], p[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)


def bev_intersection(a: np.ndarray, b: np.ndarray) -> float:
    """Area of the intersection of two boxes' footprints (convex quads, CCW)."""
    pa = list(box_corners(a)[:4, :2])
    pb = box_corners(b)[:4, :2]
    poly = pa
    for i in range(4):
        if not poly:
            return 0.0
        poly = _clip_polygon(poly, pb[i], pb[(i + 1) % 4])
    return polygon_area(poly)


def box_iou_3d(a: np.ndarray, b: np.ndarray) -> float:
    """3D IoU of two yaw-only oriented boxes (7,)."""
    z_lo = max(a[2] - a[5] / 2, b[2] - b[5] / 2)
    z_hi = min(a[2] + a[5] / 2, b[2] + b[5] / 2)
    dz = max(0.0, z_hi - z_lo)
    if dz == 0.0:
        return 0.0
    inter = bev_intersection(a, b) * dz
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    return float(inter / union) if union > 0 else 0.0


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.25) -> np.ndarray:
    """Oriented-box NMS; returns kept indices, best score first."""
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    suppressed = np.zeros(len(boxes), dtype=bool)
    for idx in order:
        if suppressed[idx]:
            continue
        keep.append(int(idx))
        rest = order[~suppressed[order]]
        for j in rest:
            if j != idx and not suppressed[j] and box_iou_3d(boxes[idx], boxes[j]) > iou_threshold:
                suppressed[j] = True
        suppressed[idx] = True
    return np.asarray(keep, dtype=np.int64)


def yaw_error(yaw_a: np.ndarray | float, yaw_b: np.ndarray | float) -> np.ndarray | float:
    """Absolute yaw difference over the full circle, radians in [0, pi]: a flip is pi."""
    return np.abs(wrap_angle(np.asarray(yaw_a) - np.asarray(yaw_b)))


def points_in_box(points: np.ndarray, box: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(N,3) points, (7,) box -> (N,) bool: inside the box grown by ``margin`` on every side."""
    c, s = np.cos(box[6]), np.sin(box[6])
    d = points[:, :3] - box[:3]
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    return (
        (np.abs(lx) <= box[3] / 2 + margin)
        & (np.abs(ly) <= box[4] / 2 + margin)
        & (np.abs(d[:, 2]) <= box[5] / 2 + margin)
    )


def box_from_T(T_frame_base: np.ndarray, center_base: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The robot's box in an upright frame from the base pose in it and the profile's box.

    ``center_base`` is the box centre in the base frame, ``size`` its full extents.
    """
    center = T_frame_base[:3, :3] @ np.asarray(center_base) + T_frame_base[:3, 3]
    return np.array([*center, *size, yaw_of(T_frame_base[:3, :3])])


def T_from_box(box: np.ndarray, center_base: np.ndarray) -> np.ndarray:
    """Inverse of box_from_T: the base pose (4,4) in the box's upright frame."""
    R = rot_z(box[6])
    return make_T(R, box[:3] - R @ np.asarray(center_base))
