import json

import numpy as np
import pytest

from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import make_T, rot_z
from robocal.model.dataset import (
    LABELLED,
    NO_ROBOT,
    PROPOSED,
    Dataset,
    DepthFrame,
    Label,
    RobotLabel,
)
from robocal.model.profiles import load_profile


@pytest.fixture
def ds(tmp_path):
    return Dataset.create(tmp_path / "rec", Sensor.from_preset("hl2_longthrow"), load_profile())


def test_round_trip_of_frames_and_labels(ds):
    depth = np.full((288, 320), 2000, np.uint16)
    T_wc = make_T(rot_z(0.2), [1, 2, 3])
    ds.write_frame(DepthFrame(id="000001", T_world_camera=T_wc, t=12.5, sequence="rec-1",
                              depth=depth, T_map_base=make_T(rot_z(1.0), [4, 5, 0])))
    ds.write_frame(DepthFrame(id="000002", T_world_camera=T_wc, t=12.7, sequence="rec-1",
                              points=np.ones((10, 3), np.float32)))
    again = Dataset(ds.root)
    assert again.ids == ["000001", "000002"]
    f = again.frame(0)
    np.testing.assert_array_equal(f.depth, depth)
    np.testing.assert_allclose(f.T_world_camera, T_wc)
    assert f.t == 12.5 and f.sequence == "rec-1" and f.robot_mask is None
    assert again.frame("000002").T_map_base is None
    assert again.frame("000002").camera_points(again.sensor).shape == (10, 3)
    # labels may be absent, partial or proposals
    assert again.label(0) is None
    robot = RobotLabel.from_pose(make_T(rot_z(0.5), [0, -1.6, -2]), again.profile)
    again.write_label("000001", Label(PROPOSED, [robot], source="detector", extra={"score": 0.8}))
    lab = again.label("000001")
    assert lab.status == PROPOSED and not lab.usable and lab.extra["score"] == 0.8
    np.testing.assert_allclose(lab.robots[0].T_world_base, robot.T_world_base)
    again.write_label("000002", Label(NO_ROBOT, source="tool"))
    assert again.label(1).usable and again.label(1).robots == []


def test_sample_puts_the_box_in_the_upright_frame(ds):
    # Camera at head height looking level along world -z; robot 3 m ahead facing the camera.
    R_wc = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    T_wc = make_T(R_wc, [0, 1.6, 0])
    R_wb = np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]])  # base x = world +z, z = world +y
    T_wb = make_T(R_wb, [0, 0, -3])
    ds.write_frame(DepthFrame(id="a", T_world_camera=T_wc, t=0.0, sequence="s",
                              depth=np.full((288, 320), 1500, np.uint16)))
    ds.write_label("a", Label(LABELLED, [RobotLabel.from_pose(T_wb, ds.profile)]))
    s = ds.sample("a")
    # upright: origin at the camera, y forward (world -z), z up
    box = s.boxes[0]
    np.testing.assert_allclose(box[:3], [0, 3 - 0.155, -1.6 + 0.62], atol=1e-9)
    np.testing.assert_allclose(box[3:6], [1.31, 0.70, 1.24])
    assert np.degrees(box[6]) == pytest.approx(-90.0)  # base x points back at the camera
    assert s.points.shape[1] == 3 and s.points.dtype == np.float32


def test_labels_are_written_atomically_and_frames_never_collide(ds):
    ds.write_label("x", Label(NO_ROBOT))
    ds.write_label("x", Label(SKIPPED := "skipped"))
    files = sorted(p.name for p in (ds.root / "labels").iterdir())
    assert files == ["x.json"]  # no temporary files left behind
    assert json.loads((ds.root / "labels" / "x.json").read_text())["status"] == SKIPPED
    with pytest.raises(ValueError, match="status"):
        Label("maybe")


def test_not_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta.json"):
        Dataset(tmp_path)


def test_a_user_profile_from_a_file_needs_no_code(tmp_path):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "bot.urdf").write_text("<robot name='bot'/>")
    prof_file = tmp_path / "bot.json"
    prof_file.write_text(json.dumps({
        "name": "bot", "parts": [{"urdf": "meshes/bot.urdf"}, {"urdf": "r2d2.urdf"}],
        "box_base": {"min": [-0.3, -0.2, 0], "max": [0.3, 0.2, 0.5]}}))
    prof = load_profile(str(prof_file))
    assert prof.name == "bot"
    np.testing.assert_allclose(prof.box_center_base, [0, 0, 0.25])
    assert prof.resolve_urdf(prof.parts[0]) == str(tmp_path / "meshes" / "bot.urdf")
    assert prof.resolve_urdf(prof.parts[1]).endswith("pybullet_data/r2d2.urdf")
    with pytest.raises(ValueError, match="unknown robot"):
        load_profile("no_such_robot")


def test_husky_iiwa_is_exactly_robot_md():
    prof = load_profile("husky_iiwa")
    np.testing.assert_allclose(prof.box_center_base, [0.155, 0.0, 0.62])
    np.testing.assert_allclose(prof.box_size, [1.31, 0.70, 1.24])
    arm = prof.parts[1]
    assert arm.urdf == "kuka_iiwa/model.urdf" and arm.xyz == (0.25, 0.0, 0.405)
    assert arm.joints == (0.0, 0.3, 0.0, -2.0, 0.0, -0.8, 0.0)
