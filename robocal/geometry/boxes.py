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
    box = np.asarray(box, dtype=np.float64)
    xy = footprints(box[None])[0]
    bottom = np.column_stack([xy, np.full(4, box[2] - box[5] / 2)])
    top = np.column_stack([xy, np.full(4, box[2] + box[5] / 2)])
    return np.concatenate([bottom, top])


def box_iou_3d(a: np.ndarray, b: np.ndarray) -> float:
    """3D IoU of two yaw-only oriented boxes (7,) (box_iou_3d_pairs on one pair)."""
    return float(box_iou_3d_pairs(np.asarray(a)[None], np.asarray(b)[None])[0])


def footprints(boxes: np.ndarray) -> np.ndarray:
    """(M,7) boxes -> (M,4,2) their footprints' corners, in box_corners' order (CCW)."""
    x = np.array([1.0, -1.0, -1.0, 1.0]) * boxes[:, 3:4] / 2  # (M,4)
    y = np.array([1.0, 1.0, -1.0, -1.0]) * boxes[:, 4:5] / 2
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])
    return np.stack([c * x - s * y + boxes[:, 0:1], s * x + c * y + boxes[:, 1:2]], axis=-1)


def _inside(points: np.ndarray, boxes: np.ndarray, tol: float) -> np.ndarray:
    """(M,K,2) points, (M,7) boxes -> (M,K): point k within box m's footprint (+ tol)."""
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])
    dx, dy = points[..., 0] - boxes[:, 0:1], points[..., 1] - boxes[:, 1:2]
    return ((np.abs(c * dx + s * dy) <= boxes[:, 3:4] / 2 + tol)
            & (np.abs(-s * dx + c * dy) <= boxes[:, 4:5] / 2 + tol))


def bev_intersection_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M,7), (M,7) boxes -> (M,) area of the intersection of a[m]'s and b[m]'s footprints.

    What clipping one footprint by the other's edges gives (tests/test_boxes.py's reference,
    Sutherland-Hodgman, one pair at a time), in one vectorised pass: the intersection of two
    convex quads is the convex polygon whose vertices are the corners of each inside the
    other and the crossings of their edges. All of those lie on its boundary, so sorted by
    angle about their mean they give its area by the shoelace formula (repeated points add
    nothing).
    """
    M = len(a)
    if M == 0:
        return np.zeros(0)
    tol = 1e-9
    pa, pb = footprints(a), footprints(b)
    a_in, b_in = _inside(pa, b, tol), _inside(pb, a, tol)
    # Edge i of a (p + t r) against edge j of b (q + u v), t and u in [0, 1]: (M,4,4).
    r = np.roll(pa, -1, axis=1) - pa
    v = np.roll(pb, -1, axis=1) - pb
    rx, ry = r[:, :, None, 0], r[:, :, None, 1]
    vx, vy = v[:, None, :, 0], v[:, None, :, 1]
    qpx = pb[:, None, :, 0] - pa[:, :, None, 0]
    qpy = pb[:, None, :, 1] - pa[:, :, None, 1]
    den = rx * vy - ry * vx
    ok = np.abs(den) > 1e-12  # parallel edges: their overlap's ends are corners, counted above
    den = np.where(ok, den, 1.0)
    t = (qpx * vy - qpy * vx) / den
    u = (qpx * ry - qpy * rx) / den
    ok &= (t >= -tol) & (t <= 1 + tol) & (u >= -tol) & (u <= 1 + tol)
    cross = np.stack([pa[:, :, None, 0] + t * rx, pa[:, :, None, 1] + t * ry], axis=-1)
    pts = np.concatenate([pa, pb, cross.reshape(M, 16, 2)], axis=1)  # (M,24,2)
    valid = np.concatenate([a_in, b_in, ok.reshape(M, 16)], axis=1)
    n = valid.sum(axis=1)
    mean = (pts * valid[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    ang = np.arctan2(pts[..., 1] - mean[:, 1:2], pts[..., 0] - mean[:, 0:1])
    order = np.argsort(np.where(valid, ang, np.inf), axis=1, kind="stable")
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    valid = np.take_along_axis(valid, order, axis=1)
    # The invalid points (sorted last) repeat the first: zero-length edges closing the loop.
    pts = np.where(valid[..., None], pts, pts[:, :1]) - mean[:, None]  # about the mean:
    x, y = pts[..., 0], pts[..., 1]  # the shoelace's rounding then does not grow with range
    area = 0.5 * np.abs((x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1))
    # Footprints that only touch (an edge or a corner in common) leave rounding's 1e-16 m^2:
    # they do not overlap, so that NMS at a zero threshold keeps both.
    return np.where((n >= 3) & (area > 1e-12), area, 0.0)


def box_iou_3d_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M,7), (M,7) boxes -> (M,) box_iou_3d of a[m] and b[m], vectorised.

    Sizes must be positive (the Detector clamps its boxes' to 1 mm): the tolerances are
    absolute (1e-9 m), exact to rounding for boxes from a millimetre to hundreds of metres."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    dz = np.clip(np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
                 - np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2), 0.0, None)
    # Footprints farther apart than their circumscribed circles cannot meet.
    reach = (np.hypot(a[:, 3], a[:, 4]) + np.hypot(b[:, 3], b[:, 4])) / 2
    near = (dz > 0) & (np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]) < reach)
    inter = np.zeros(len(a))
    if near.any():
        inter[near] = bev_intersection_pairs(a[near], b[near]) * dz[near]
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.25) -> np.ndarray:
    """Oriented-box NMS; returns kept indices, best score first.

    Greedy: the best remaining box is kept and suppresses every remaining box whose IoU with
    it exceeds the threshold. The IoUs of all ordered pairs come from one vectorised pass
    (box_iou_3d_pairs), row i with box i first, as a loop from the kept box would compute
    them (the IoU is symmetric only to rounding, 1e-15)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    i, j = np.nonzero(~np.eye(n, dtype=bool))
    overlaps = np.zeros((n, n), dtype=bool)
    overlaps[i, j] = box_iou_3d_pairs(boxes[i], boxes[j]) > iou_threshold
    keep: list[int] = []
    suppressed = np.zeros(n, dtype=bool)
    for idx in np.argsort(-np.asarray(scores), kind="stable"):
        if suppressed[idx]:
            continue
        keep.append(int(idx))
        suppressed |= overlaps[idx]
        suppressed[idx] = True
    return np.asarray(keep, dtype=np.int64)


def yaw_error(yaw_a: np.ndarray | float, yaw_b: np.ndarray | float) -> np.ndarray | float:
    """Absolute yaw difference over the full circle, radians in [0, pi]: a flip is pi."""
    return np.abs(wrap_angle(np.asarray(yaw_a) - np.asarray(yaw_b)))


def points_in_box(points: np.ndarray, box: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(N,3) points, (7,) box -> (N,) bool: inside the box grown by ``margin`` on every side."""
    box = np.asarray(box, dtype=np.float64)
    in_footprint = _inside(points[None, :, :2], box[None], margin)[0]
    return in_footprint & (np.abs(points[:, 2] - box[2]) <= box[5] / 2 + margin)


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
