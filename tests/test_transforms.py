import numpy as np
import pytest

from robocal.geometry.transforms import (
    T_from_list,
    T_to_list,
    TransformError,
    compose,
    inv_T,
    make_T,
    rot_x,
    rot_y,
    rot_z,
    transform_points,
    validate_T,
)
from robocal.geometry.upright import T_world_upright


def random_T(rng):
    return make_T(rot_z(rng.uniform(-3, 3)) @ rot_y(rng.uniform(-3, 3)) @ rot_x(rng.uniform(-3, 3)),
                  rng.normal(size=3) * 5)


def test_inverse_and_compose_round_trip():
    rng = np.random.default_rng(1)
    T_a_b, T_b_c = random_T(rng), random_T(rng)
    np.testing.assert_allclose(compose(T_a_b, inv_T(T_a_b)), np.eye(4), atol=1e-12)
    p_c = rng.normal(size=(10, 3))
    p_a = transform_points(compose(T_a_b, T_b_c), p_c)
    np.testing.assert_allclose(p_a, transform_points(T_a_b, transform_points(T_b_c, p_c)))
    np.testing.assert_allclose(inv_T(T_a_b), np.linalg.inv(T_a_b), atol=1e-12)


def test_wire_form_is_row_major():
    T = make_T(rot_z(0.3), [1.0, 2.0, 3.0])
    values = T_to_list(T)
    assert values[3] == 1.0 and values[7] == 2.0 and values[11] == 3.0  # translation column
    assert values[12:] == [0.0, 0.0, 0.0, 1.0]
    np.testing.assert_array_equal(T_from_list(values), T)
    # float32 on the wire still validates
    np.testing.assert_allclose(T_from_list(np.float32(values)), T, atol=1e-6)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.diag([1.0, 1.0, -1.0, 1.0]), "mirrored"),
        (np.diag([2.0, 2.0, 2.0, 1.0]), "orthonormal"),
        (np.zeros((4, 4)), "last row"),
        (np.vstack([np.zeros((3, 4)), [0, 0, 0, 1]]), "all zeros"),
        (np.full((4, 4), np.nan), "NaN"),
    ],
)
def test_validate_rejects_improper_transforms(bad, match):
    with pytest.raises(TransformError, match=match):
        validate_T(bad)


def test_from_list_rejects_wrong_length():
    with pytest.raises(TransformError, match="16 numbers"):
        T_from_list([1.0] * 12)


@pytest.mark.parametrize("up", [(0, 1, 0), (0, 0, 1), (0, -1, 0), (0.3, 0.9, 0.1)])
def test_upright_frame_is_gravity_aligned_and_right_handed(up):
    rng = np.random.default_rng(2)
    for _ in range(20):
        T_wc = random_T(rng)
        T_wu = T_world_upright(T_wc, up)
        R = T_wu[:3, :3]
        up_n = np.asarray(up, float) / np.linalg.norm(up)
        np.testing.assert_allclose(R[:, 2], up_n, atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(T_wu[:3, 3], T_wc[:3, 3])  # origin at the camera
        # the upright y axis is the camera's view direction made horizontal
        fwd = T_wc[:3, 2] - np.dot(T_wc[:3, 2], up_n) * up_n
        if np.linalg.norm(fwd) > 0.3:
            np.testing.assert_allclose(R[:, 1], fwd / np.linalg.norm(fwd), atol=1e-12)


def test_upright_frame_of_a_level_camera():
    # A HoloLens camera looking level along world -z (y up): upright y = -z, x = camera right.
    R_wc = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # camera x=world x, y=down, z=-z
    T_wu = T_world_upright(make_T(R_wc, [0, 1.6, 0]), (0, 1, 0))
    np.testing.assert_allclose(T_wu[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)


def test_detection_to_world_and_back_recovers_the_truth():
    from robocal.geometry.boxes import T_from_box
    from robocal.geometry.upright import detection_to_world, label_to_upright

    rng = np.random.default_rng(5)
    center_base, size = np.array([0.1, 0.0, 0.4]), np.array([1.0, 0.7, 1.1])
    for _ in range(20):
        # ground truth in the world: a robot standing on the floor (y up), yawed at random
        T_wb = make_T(rot_x(-np.pi / 2) @ rot_z(rng.uniform(-3, 3)),
                      [rng.normal(), 0.0, rng.normal()])
        center_w = T_wb[:3, :3] @ center_base + T_wb[:3, 3]
        T_wu = T_world_upright(random_T(rng), (0, 1, 0))
        box = label_to_upright(T_wu, T_wb, center_w, size)
        np.testing.assert_allclose(box[3:6], size)
        # what the detector would report for that box, mapped back, is the truth
        T_ub = T_from_box(box, center_base)
        T_wb2, center_w2 = detection_to_world(T_wu, T_ub, box[:3], box[3:6])
        np.testing.assert_allclose(T_wb2, T_wb, atol=1e-9)
        np.testing.assert_allclose(center_w2, center_w, atol=1e-9)
    with pytest.raises(ValueError, match="3-vector"):
        detection_to_world(np.eye(4), np.eye(4), np.zeros(3), np.zeros(2))


def test_axis_angle_matches_the_elementary_rotations() -> None:
    from robocal.geometry.transforms import axis_angle_to_R, rot_x, rot_z

    for a in (-2.5, -0.3, 0.0, 0.7, 3.1):
        np.testing.assert_allclose(axis_angle_to_R([0, 0, 2.0], a), rot_z(a), atol=1e-12)
        np.testing.assert_allclose(axis_angle_to_R([1.0, 0, 0], a), rot_x(a), atol=1e-12)
