import numpy as np
import pytest

from robocal.geometry.boxes import points_in_box
from robocal.model.augment import AugmentConfig, augment, flip_x, flip_y, rotate_z, scale, subsample


@pytest.fixture
def scene():
    rng = np.random.default_rng(5)
    boxes = np.array([[0.5, 2.0, 0.62, 1.31, 0.7, 1.24, 0.8],
                      [-1.5, 3.0, 0.62, 1.31, 0.7, 1.24, -2.9]])
    pts = rng.uniform([-3, 0, 0], [3, 5, 1.5], size=(20_000, 3)).astype(np.float32)
    return pts, boxes


def inside_sets(pts, boxes):
    # A small negative margin keeps float round-off on the faces from deciding membership.
    return [points_in_box(pts, b, margin=-1e-4) for b in boxes]


@pytest.mark.parametrize(
    "fn",
    [flip_x, flip_y, lambda p, b: rotate_z(p, b, 1.1), lambda p, b: rotate_z(p, b, -3.0),
     lambda p, b: scale(p, b, 1.15), lambda p, b: scale(p, b, 0.85)],
    ids=["flip_x", "flip_y", "rot+", "rot-", "scale+", "scale-"],
)
def test_each_augmentation_keeps_the_points_inside_each_box(scene, fn):
    pts, boxes = scene
    before = inside_sets(pts, boxes)
    assert all(m.sum() > 100 for m in before)
    p2, b2 = fn(pts, boxes)
    after = inside_sets(p2, b2)
    for m0, m1 in zip(before, after, strict=True):
        np.testing.assert_array_equal(m0, m1)


def test_flip_yaw_follows_the_paper():
    _, b = flip_x(np.zeros((1, 3), np.float32), np.array([[1, 2, 0.5, 1, 1, 1, 0.3]]))
    assert b[0, 6] == pytest.approx(np.pi - 0.3)
    _, b = flip_y(np.zeros((1, 3), np.float32), np.array([[1, 2, 0.5, 1, 1, 1, 0.3]]))
    assert b[0, 6] == pytest.approx(-0.3)


def test_random_augment_keeps_points_in_boxes(scene):
    pts, boxes = scene
    rng = np.random.default_rng(0)
    before = inside_sets(pts, boxes)
    for _ in range(10):
        p2, b2 = augment(pts, boxes, rng, AugmentConfig())
        for m0, m1 in zip(before, inside_sets(p2, b2), strict=True):
            np.testing.assert_array_equal(m0, m1)


def test_subsample_gives_exactly_n_points():
    rng = np.random.default_rng(0)
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    few = subsample(pts, 4, rng)
    assert few.shape == (4, 3) and len(np.unique(few[:, 0])) == 4
    many = subsample(pts, 25, rng)
    assert many.shape == (25, 3) and set(many[:, 0]) == set(pts[:, 0])
    with pytest.raises(ValueError):
        subsample(pts[:0], 5, rng)
