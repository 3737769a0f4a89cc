import numpy as np
import pytest

from robocal.geometry.boxes import (
    T_from_box,
    box_corners,
    box_from_T,
    box_iou_3d,
    box_iou_3d_pairs,
    nms,
    points_in_box,
    yaw_error,
)
from robocal.geometry.transforms import make_T, rot_z
from robocal.model.profiles import load_profile

BOX = np.array([1.0, 2.0, 0.62, 1.31, 0.70, 1.24, 0.4])


# -- the brute-force references: polygon clipping one pair at a time, greedy NMS over it -----


def _clip_polygon(subject: list[np.ndarray], a: np.ndarray, b: np.ndarray) -> list[np.ndarray]:
    """Sutherland-Hodgman: keep the part of a polygon left of the directed edge a -> b."""

    def side(p: np.ndarray) -> float:
        return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

    out: list[np.ndarray] = []
    for i in range(len(subject)):
        p, q = subject[i], subject[(i + 1) % len(subject)]
        sp, sq = side(p), side(q)
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            out.append(p + sp / (sp - sq) * (q - p))
    return out


def polygon_area(poly) -> float:
    """Shoelace area of a simple polygon given as (K, 2) vertices in order."""
    if len(poly) < 3:
        return 0.0
    x, y = np.asarray(poly)[:, 0], np.asarray(poly)[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)


def reference_iou(a: np.ndarray, b: np.ndarray) -> float:
    """3D IoU by clipping a's footprint by b's four edges, one pair at a time."""
    dz = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
    if dz == 0.0:
        return 0.0
    poly, pb = list(box_corners(a)[:4, :2]), box_corners(b)[:4, :2]
    for i in range(4):
        poly = _clip_polygon(poly, pb[i], pb[(i + 1) % 4]) if poly else poly
    inter = polygon_area(poly) * dz
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    return inter / union if union > 0 else 0.0


def reference_nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> list[int]:
    keep: list[int] = []
    suppressed = np.zeros(len(boxes), dtype=bool)
    for i in np.argsort(-scores, kind="stable"):
        if not suppressed[i]:
            keep.append(int(i))
            suppressed |= np.array([reference_iou(boxes[i], b) > thr for b in boxes])
    return keep


def random_boxes(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    """n boxes around the origin, sizes 0.2-1.5 m, any yaw; a few exact copies, half turns,
    quarter turns and boxes sharing an edge among them (the degenerate cases)."""
    b = np.column_stack([rng.uniform(-spread, spread, (n, 2)), rng.uniform(0, 1, n),
                         rng.uniform(0.2, 1.5, (n, 3)), rng.uniform(-4, 4, n)])
    k = n // 6
    b[k:2 * k] = b[:k]
    b[2 * k:3 * k] = b[:k] + [0, 0, 0, 0, 0, 0, np.pi]
    b[3 * k:4 * k] = b[:k] + [0, 0, 0, 0, 0, 0, np.pi / 2]
    shift = np.column_stack([np.cos(b[:k, 6]), np.sin(b[:k, 6])]) * b[:k, 3:4]
    b[4 * k:5 * k] = b[:k]
    b[4 * k:5 * k, :2] += shift  # touching end to end: IoU 0
    return b


@pytest.mark.parametrize("seed", range(4))
def test_vectorised_iou_matches_the_clipping_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    b = random_boxes(rng, 300, 1.0)
    i, j = rng.integers(0, len(b), (2, 3000))
    got = box_iou_3d_pairs(b[i], b[j])
    want = np.array([reference_iou(b[x], b[y]) for x, y in zip(i, j, strict=True)])
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert (got[i == j] == pytest.approx(1.0))
    assert box_iou_3d_pairs(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0,)


@pytest.mark.parametrize("seed", range(4))
def test_nms_matches_the_brute_force_reference(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    for n, spread in ((1, 1.0), (8, 0.5), (40, 1.5), (64, 3.0)):
        boxes = random_boxes(rng, n, spread)
        scores = rng.uniform(0, 1, n)
        for thr in (0.01, 0.25, 0.5):  # at 0, touching boxes: rounding's 1e-16 decides
            assert nms(boxes, scores, thr).tolist() == reference_nms(boxes, scores, thr)
    assert nms(np.zeros((0, 7)), np.zeros(0)).tolist() == []


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.2])
def test_touching_boxes_do_not_overlap(yaw: float) -> None:
    a = BOX.copy()
    a[6] = yaw
    ahead, beside = a.copy(), a.copy()
    ahead[:2] += a[3] * np.array([np.cos(yaw), np.sin(yaw)])
    beside[:2] += a[4] * np.array([-np.sin(yaw), np.cos(yaw)])
    corner = ahead.copy()
    corner[:2] += beside[:2] - a[:2]
    others = np.stack([ahead, beside, corner])
    assert box_iou_3d_pairs(np.broadcast_to(a, (3, 7)), others).tolist() == [0.0, 0.0, 0.0]
    assert nms(np.vstack([a, others]), np.array([0.9, 0.8, 0.7, 0.6]), 0.0).tolist() == \
        [0, 1, 2, 3]


def test_identical_boxes_give_one():
    assert box_iou_3d(BOX, BOX) == pytest.approx(1.0)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0])
def test_box_shifted_by_half_its_length_gives_one_third(yaw):
    a = BOX.copy()
    a[6] = yaw
    b = a.copy()
    b[:2] += 0.5 * a[3] * np.array([np.cos(yaw), np.sin(yaw)])
    # overlap is half a box; union is one and a half boxes
    assert box_iou_3d(a, b) == pytest.approx(1 / 3)


def test_vertical_shift_scales_iou_by_overlap():
    b = BOX.copy()
    b[2] += BOX[5] / 2
    assert box_iou_3d(BOX, b) == pytest.approx(1 / 3)


def test_rotated_squares_against_hand_computed_octagon():
    # Two unit cubes at the origin, one rotated 45 degrees: the footprint overlap is a regular
    # octagon with inradius 1/2, area 2 (sqrt(2) - 1) = 0.828...
    a = np.array([0, 0, 0.5, 1, 1, 1, 0.0])
    b = np.array([0, 0, 0.5, 1, 1, 1, np.pi / 4])
    inter = 2 * (np.sqrt(2) - 1)
    assert box_iou_3d(a, b) == pytest.approx(inter / (2 - inter))


def test_rotated_rectangles_against_hand_computed_polygon():
    # A 2x1 box and the same box turned 90 degrees: the overlap is the central 1x1 square.
    a = np.array([0, 0, 0.5, 2, 1, 1, 0.0])
    b = np.array([0, 0, 0.5, 2, 1, 1, np.pi / 2])
    assert box_iou_3d(a, b) == pytest.approx(1 / 3)
    # Offset along x by 0.75: the overlap is x in [0.25, 1], y in [-0.5, 0.5] ... of a (2 x 1)
    # and b spans x in [0.25, 1.25], y in [-1, 1]: intersection 0.75 x 1.
    b[0] = 0.75
    assert box_iou_3d(a, b) == pytest.approx(0.75 / (2 + 2 - 0.75))


def test_iou_is_symmetric_and_bounded():
    rng = np.random.default_rng(3)
    for _ in range(200):
        a = np.r_[rng.normal(size=3) * 0.5, rng.uniform(0.2, 2, 3), rng.uniform(-4, 4)]
        b = np.r_[rng.normal(size=3) * 0.5, rng.uniform(0.2, 2, 3), rng.uniform(-4, 4)]
        ab, ba = box_iou_3d(a, b), box_iou_3d(b, a)
        assert ab == pytest.approx(ba, abs=1e-9)
        assert 0.0 <= ab <= 1.0


def test_iou_monte_carlo_reference():
    rng = np.random.default_rng(4)
    a = np.array([0.1, 0.0, 0.6, 1.31, 0.7, 1.24, 0.3])
    b = np.array([0.4, 0.2, 0.7, 1.31, 0.7, 1.24, 1.1])
    pts = rng.uniform(-1.5, 1.5, size=(400_000, 3)) + [0.25, 0.1, 0.65]
    ia, ib = points_in_box(pts, a), points_in_box(pts, b)
    mc = (ia & ib).sum() / (ia | ib).sum()
    assert box_iou_3d(a, b) == pytest.approx(mc, abs=0.01)


def test_half_turn_keeps_iou_but_is_a_180_degree_error():
    flipped = BOX.copy()
    flipped[6] += np.pi
    assert box_iou_3d(BOX, flipped) == pytest.approx(1.0)
    assert np.degrees(yaw_error(BOX[6], flipped[6])) == pytest.approx(180.0)
    assert np.degrees(yaw_error(np.radians(179), np.radians(-179))) == pytest.approx(2.0)


def test_corners_and_polygon_area():
    c = box_corners(BOX)
    assert c.shape == (8, 3)
    assert polygon_area(c[:4, :2]) == pytest.approx(BOX[3] * BOX[4])  # the tests' own
    assert c[:4, 2] == pytest.approx(BOX[2] - BOX[5] / 2)
    assert np.allclose(c.mean(axis=0), BOX[:3])


def test_box_and_base_pose_round_trip_through_the_profile():
    prof = load_profile("husky_iiwa")
    T_u_b = make_T(rot_z(2.5), [1.0, 3.0, -1.6])
    box = box_from_T(T_u_b, prof.box_center_base, prof.box_size)
    # the box centre is 0.155 m ahead of the base along its x and 0.62 m up
    np.testing.assert_allclose(box[:3], [1 + 0.155 * np.cos(2.5), 3 + 0.155 * np.sin(2.5),
                                         -1.6 + 0.62])
    np.testing.assert_allclose(T_from_box(box, prof.box_center_base), T_u_b, atol=1e-12)


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.stack([BOX, BOX + [0.05, 0, 0, 0, 0, 0, 0.05], BOX + [5, 0, 0, 0, 0, 0, 0]])
    keep = nms(boxes, np.array([0.5, 0.9, 0.3]), iou_threshold=0.25)
    assert keep.tolist() == [1, 2]
    assert box_iou_3d(boxes[1], boxes[1]) == pytest.approx(1.0)
    assert box_iou_3d(boxes[0], boxes[2]) == 0.0
