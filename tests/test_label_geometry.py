"""The 3-click geometry: exact boxes from exact corners, in any click order, at any yaw."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from robocal.geometry.boxes import box_corners, box_from_T, box_iou_3d
from robocal.geometry.transforms import inv_T, make_T, rot_z, transform_points, yaw_of
from robocal.geometry.upright import R_zup_from_yup, T_world_upright
from robocal.labeler.geometry import (
    GeometryConfig,
    box_from_corners,
    box_outline,
    right_angle_corner,
    turn_box,
)
from tests.test_label_helpers import (
    CENTER_BASE,
    SIZE,
    base_corners,
    scene,
    truth_center,
    truth_pose,
)

YAWS = [0.0, 0.4, 1.3, np.pi / 2, 2.5, np.pi, -2.0, -np.pi / 2 + 0.1]

@pytest.mark.parametrize("yaw", YAWS)
def test_exact_box_for_every_click_order_and_every_3_of_4_corners(yaw: float) -> None:
    T = truth_pose(yaw)
    pts = scene(T, seed=int(yaw * 100) % 7)
    four = base_corners(T)
    front = T[:3, 0]
    viewpoint = T[:3, 3] + 3.0 * T[:3, 0] + np.array([0.5, 1.7, 0.0])  # a headset ahead
    for omit in range(4):
        three = np.delete(four, omit, axis=0)
        for order in itertools.permutations(range(3)):
            clicks = three[list(order)]
            for hint in ({"front": front}, {"viewpoint": viewpoint}):
                b = box_from_corners(pts, clicks, (0, 1, 0), center_base=CENTER_BASE, **hint)
                np.testing.assert_allclose(b.T_world_base, T, atol=1e-9)
                np.testing.assert_allclose(b.size, SIZE, atol=1e-9)
                np.testing.assert_allclose(b.center, truth_center(T), atol=1e-9)
                assert b.snapped and b.tilt_deg < 1e-6
                # the rectangle is the base's footprint, in base-frame order
                np.testing.assert_allclose(b.corners, base_corners(T), atol=1e-9)
                # the omitted corner is found: the right-angle click is the one opposite it
                assert np.linalg.norm(clicks[b.corner_index] - four[(omit + 2) % 4]) < 1e-9


@pytest.mark.parametrize("yaw", YAWS[:4])
def test_without_a_hint_the_box_is_right_up_to_its_front(yaw: float) -> None:
    T = truth_pose(yaw)
    pts = scene(T)
    yaws = set()
    for order in itertools.permutations(range(3)):
        b = box_from_corners(pts, base_corners(T)[:3][list(order)], (0, 1, 0))
        np.testing.assert_allclose(b.size, SIZE, atol=1e-9)
        np.testing.assert_allclose(b.center, truth_center(T), atol=1e-9)
        # center_base 0: the origin is the footprint's centre
        np.testing.assert_allclose(b.T_world_base[:3, 3], b.center - [0, SIZE[2] / 2, 0],
                                   atol=1e-9)
        cos = float(np.dot(b.T_world_base[:3, 0], T[:3, 0]))
        assert abs(abs(cos) - 1.0) < 1e-9  # base x along the robot's length, either way
        yaws.add(round(cos))
    assert len(yaws) == 1  # the click order never decides the front


def test_z_up_world_and_a_wide_robot() -> None:
    T = truth_pose(0.7, origin=(1.0, 2.0, 0.0), up="z")
    pts = scene(T)
    b = box_from_corners(pts, base_corners(T)[[3, 0, 1]], (0, 0, 1), front=T[:3, 0],
                         center_base=CENTER_BASE)
    np.testing.assert_allclose(b.T_world_base, T, atol=1e-9)
    # A robot wider than long: base x along the shorter side, same box otherwise.
    w = box_from_corners(pts, base_corners(T)[:3], (0, 0, 1), front=T[:3, 1],
                         length_is_longer=False)
    np.testing.assert_allclose(w.size, [SIZE[1], SIZE[0], SIZE[2]], atol=1e-9)
    np.testing.assert_allclose(w.T_world_base[:3, 0], T[:3, 1], atol=1e-9)


def test_the_height_threshold_keeps_ceilings_and_lamps_out() -> None:
    T = truth_pose(0.3)
    pts = scene(T)
    b = box_from_corners(pts, base_corners(T)[:3], (0, 1, 0))
    assert b.size[2] == pytest.approx(SIZE[2], abs=1e-9)  # not the 2.7 m lamp, not 3 m
    # Raise the threshold over the lamp and the lamp becomes the robot's top.
    high = box_from_corners(pts, base_corners(T)[:3], (0, 1, 0),
                            cfg=GeometryConfig(max_height_m=2.9))
    assert 2.7 <= high.size[2] <= 2.75
    assert b.n_points > 1000


def test_noisy_clicks_give_a_close_level_box() -> None:
    rng = np.random.default_rng(5)
    for yaw in YAWS:
        T = truth_pose(yaw)
        pts = scene(T)
        clicks = base_corners(T)[:3] + rng.normal(0, 0.01, (3, 3))
        b = box_from_corners(pts, clicks, (0, 1, 0), front=T[:3, 0], center_base=CENTER_BASE)
        assert b.snapped  # 1 cm of noise on a 0.7 m edge tilts the plane ~1 degree
        R = b.T_world_base[:3, :3]
        np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)
        assert abs(np.degrees(np.arctan2(np.dot(np.cross(T[:3, 0], R[:, 0]), [0, 1, 0]),
                                         np.dot(T[:3, 0], R[:, 0])))) < 3.0
        assert np.linalg.norm(b.center - truth_center(T)) < 0.03
        np.testing.assert_allclose(b.size[:2], SIZE[:2], atol=0.04)


def test_a_ramp_keeps_its_plane() -> None:
    """A base plane tilted beyond snap_deg: base z is the plane's normal, the box exact."""
    tilt = np.radians(10)
    R_ramp = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt),
                                                                     np.cos(tilt)]])
    T = make_T(R_ramp @ truth_pose(0.9)[:3, :3], (0.5, -1.5, 2.0))
    b = box_from_corners(scene(T), base_corners(T)[[2, 0, 1]], (0, 1, 0), front=T[:3, 0],
                         center_base=CENTER_BASE)
    assert not b.snapped and b.tilt_deg == pytest.approx(10.0, abs=1e-6)
    np.testing.assert_allclose(b.T_world_base, T, atol=1e-9)
    np.testing.assert_allclose(b.size, SIZE, atol=1e-9)


def test_repeated_collinear_and_bad_clicks_get_clear_errors() -> None:
    T = truth_pose(0.2)
    pts = scene(T)
    c = base_corners(T)
    with pytest.raises(ValueError, match="clicks 1 and 3 are the same corner"):
        box_from_corners(pts, [c[0], c[1], c[0]], (0, 1, 0))
    with pytest.raises(ValueError, match="same corner"):
        box_from_corners(pts, [c[0], c[1], c[1] + 0.01], (0, 1, 0))
    with pytest.raises(ValueError, match="lie on a line"):
        box_from_corners(pts, [c[0], c[1], 2 * c[1] - c[0]], (0, 1, 0))
    with pytest.raises(ValueError, match="lie on a line"):  # the 3rd click between the others
        box_from_corners(pts, [c[0], (c[0] + c[1]) / 2, c[1]], (0, 1, 0))
    with pytest.raises(ValueError, match="no right angle"):
        # an equilateral triangle: 60 degrees at every click
        R60 = R_zup_from_yup().T @ rot_z(np.pi / 3) @ R_zup_from_yup()
        box_from_corners(pts, [c[0], c[1], c[1] + R60 @ (c[0] - c[1])], (0, 1, 0))
    with pytest.raises(ValueError, match="degrees from level"):  # corners up the robot's side
        up = np.array([0.0, 1.0, 0.0])
        box_from_corners(pts, [c[0], c[1], c[1] + up], (0, 1, 0))
    with pytest.raises(ValueError, match="no point inside the rectangle"):  # bare floor
        box_from_corners(pts, c[:3] + 3.0 * T[:3, 1], (0, 1, 0))
    with pytest.raises(ValueError, match="exactly 3 corners"):
        box_from_corners(pts, c, (0, 1, 0))
    with pytest.raises(ValueError, match="NaN"):
        box_from_corners(pts, [c[0], c[1], [np.nan, 0, 0]], (0, 1, 0))
    assert right_angle_corner([c[1], c[0], c[3]])[0] == 1


def test_turn_box_flips_and_turns_about_the_box() -> None:
    T = truth_pose(1.1)
    center = truth_center(T)
    flipped, size = turn_box(T, SIZE, center, 2)
    np.testing.assert_allclose(flipped[:3, 0], -T[:3, 0], atol=1e-12)
    np.testing.assert_allclose(flipped[:3, 2], T[:3, 2], atol=1e-12)
    np.testing.assert_allclose(size, SIZE)
    # the base origin keeps the profile's place relative to the box, in the turned frame
    np.testing.assert_allclose(flipped[:3, :3].T @ (center - flipped[:3, 3]), CENTER_BASE,
                               atol=1e-12)
    back, _ = turn_box(flipped, size, center, 2)
    np.testing.assert_array_equal(back, T)
    quarter, qsize = turn_box(T, SIZE, center, 1)
    np.testing.assert_allclose(qsize, SIZE[[1, 0, 2]])
    np.testing.assert_allclose(quarter[:3, 0], T[:3, 1], atol=1e-12)
    # the outline is the same box however it is turned
    a = box_outline(T, SIZE, center)
    for Tk, sk in ((flipped, size), (quarter, qsize)):
        b = box_outline(Tk, sk, center)
        assert max(np.min(np.linalg.norm(b - p, axis=1)) for p in a) < 1e-9


def test_outline_matches_model_boxes() -> None:
    """box_outline in the world = geometry.boxes.box_corners of the upright box, carried back."""
    T = truth_pose(-0.8)
    T_wc = make_T(np.eye(3), (0.0, 0.0, 0.0))
    T_wc[:3, :3] = R_zup_from_yup().T @ rot_z(0.3) @ np.array([[1, 0, 0], [0, 0, 1],
                                                               [0, -1, 0]])
    T_wu = T_world_upright(T_wc, (0, 1, 0))
    T_ub = inv_T(T_wu) @ T
    box = box_from_T(T_ub, CENTER_BASE, SIZE)
    np.testing.assert_allclose(transform_points(T_wu, box_corners(box)),
                               box_outline(T, SIZE, truth_center(T)), atol=1e-9)
    assert yaw_of(T_ub[:3, :3]) == pytest.approx(box[6])


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two frames of the real renderer, without sensor artefacts (the geometry alone)."""
    from robocal.model.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("labelsynth") / "ds"
    generate(out, 2, seed=0, workers=1, cfg=SynthConfig(frames_per_sequence=2,
                                                        artefacts=False))
    return out


def test_rendered_frame_box_from_its_true_corners(rendered: Path) -> None:
    """On the renderer's depth the box's footprint and heading are exact; its height is the
    highest visible robot point (the profile's box is measured from the meshes)."""
    from robocal.model.dataset import Dataset

    ds = Dataset(rendered)
    for fid in ds.ids:
        label = ds.label(fid)
        assert label.status == "labelled"
        truth = label.robots[0]
        frame = ds.frame(fid)
        pts = transform_points(frame.T_world_camera, frame.camera_points(ds.sensor))
        c = base_corners(truth.T_world_base)[[1, 3, 0]]
        b = box_from_corners(pts, c, ds.world_up, viewpoint=frame.T_world_camera[:3, 3],
                             center_base=ds.profile.box_center_base)
        np.testing.assert_allclose(b.T_world_base[:3, :3], truth.T_world_base[:3, :3],
                                   atol=1e-9)
        np.testing.assert_allclose(b.T_world_base[:3, 3], truth.T_world_base[:3, 3],
                                   atol=1e-6)
        assert 1.0 < b.size[2] <= SIZE[2] + 0.02
        T_uw = inv_T(T_world_upright(frame.T_world_camera, ds.world_up))
        mine = box_from_T(T_uw @ b.T_world_base, np.zeros(3), b.size)
        mine[:3] = transform_points(T_uw, b.center[None])[0]
        gt = box_from_T(T_uw @ truth.T_world_base, np.zeros(3), truth.size)
        gt[:3] = transform_points(T_uw, truth.center[None])[0]
        assert box_iou_3d(mine, gt) > 0.8
