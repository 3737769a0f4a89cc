"""The synthetic generator against ground truth it cannot fake: geometry and determinism."""

import filecmp

import numpy as np
import pytest

from robocal.geometry.boxes import points_in_box
from robocal.geometry.transforms import T_from_list, inv_T, transform_points, wrap_angle
from robocal.model.dataset import LABELLED, NO_ROBOT, Dataset
from robocal.model.synth import SynthConfig, generate


def robot_points_inside(ds: Dataset, i: int) -> tuple[int, int]:
    """(robot pixels inside the true box grown by 3 cm, robot pixels) for frame i."""
    f, s = ds.frame(i), ds.sample(i)
    sens = ds.sensor
    metres = f.depth.astype(np.float64) * sens.depth_unit_m
    valid = (f.depth > 0) & (metres >= sens.min_m) & (metres <= sens.max_m)
    pts = transform_points(inv_T(s.T_world_upright) @ f.T_world_camera, sens.points(f.depth))
    robot = f.robot_mask[valid]  # points come in row-major order of the valid pixels
    if not robot.any():
        return 0, 0
    return int(points_in_box(pts[robot], s.boxes[0], margin=0.03).sum()), int(robot.sum())


def test_robot_pixels_lie_in_the_true_box_clean(clean_dataset):
    ds = Dataset(clean_dataset)
    checked = 0
    for i in range(len(ds)):
        inside, total = robot_points_inside(ds, i)
        if total:
            assert inside / total >= 0.97, f"frame {i}: {inside}/{total}"
            checked += 1
    assert checked >= 10


def test_robot_pixels_lie_in_the_true_box_with_artefacts(small_dataset):
    ds = Dataset(small_dataset)
    counts = np.array([robot_points_inside(ds, i) for i in range(len(ds))])
    assert counts[:, 1].sum() > 10_000
    assert counts[:, 0].sum() / counts[:, 1].sum() >= 0.97


def test_floor_under_the_robot_is_at_map_z_zero(small_dataset):
    ds = Dataset(small_dataset)
    medians = []
    for i in range(len(ds)):
        f, lab = ds.frame(i), ds.label(i)
        T_map_world = T_from_list(lab.extra["truth"]["T_map_world"])
        T_map_base = T_from_list(lab.extra["truth"]["T_map_base"])
        sens = ds.sensor
        metres = f.depth.astype(np.float64) * sens.depth_unit_m
        valid = (f.depth > 0) & (metres >= sens.min_m) & (metres <= sens.max_m)
        p_map = transform_points(T_map_world @ f.T_world_camera, sens.points(f.depth))
        near = np.linalg.norm(p_map[:, :2] - T_map_base[:2, 3], axis=1) < 1.5
        floor = near & ~f.robot_mask[valid] & (np.abs(p_map[:, 2]) < 0.15)
        if floor.sum() > 200:
            medians.append(np.median(p_map[floor, 2]))
    assert len(medians) >= 20
    assert np.max(np.abs(medians)) < 0.01


def test_labels_and_poses_are_consistent(small_dataset):
    ds = Dataset(small_dataset)
    for i in range(len(ds)):
        f, lab = ds.frame(i), ds.label(i)
        T_map_world = T_from_list(lab.extra["truth"]["T_map_world"])
        T_map_base = T_from_list(lab.extra["truth"]["T_map_base"])
        # world is y-up: its up axis maps to the map's +z
        np.testing.assert_allclose(T_map_world[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-9)
        # the reported pose is the true one plus localisation noise
        assert np.linalg.norm(f.T_map_base[:3, 3] - T_map_base[:3, 3]) < 0.15
        if lab.status == LABELLED:
            T_wb = lab.robots[0].T_world_base
            np.testing.assert_allclose(T_map_world @ T_wb, T_map_base, atol=1e-9)
            assert lab.extra["visible_points"] > 0
        else:
            assert lab.extra["visible_points"] == 0


def test_default_run_has_distractors_and_frames_without_the_robot(small_dataset):
    ds = Dataset(small_dataset)
    labels = [ds.label(i) for i in range(len(ds))]
    assert sum(lab.status == NO_ROBOT for lab in labels) >= 2
    assert sum(lab.status == LABELLED for lab in labels) >= len(labels) // 2
    assert any(lab.extra["scene"]["distractors"] > 0 for lab in labels)
    # the sensor's range limits are left to the reader: raw values beyond max_m exist
    f = ds.frame(0)
    assert (f.depth * ds.sensor.depth_unit_m > ds.sensor.max_m).any()
    assert (f.depth == 0).any()


def test_same_seed_gives_identical_files_whatever_the_workers(tmp_path):
    cfg = SynthConfig(frames_per_sequence=3)
    generate(tmp_path / "a", 6, seed=11, workers=1, cfg=cfg)
    generate(tmp_path / "b", 6, seed=11, workers=2, cfg=cfg)
    generate(tmp_path / "c", 6, seed=12, workers=1, cfg=cfg)
    names = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*")
                   if p.is_file())
    assert len(names) == 2 + 2 * 6
    for name in names:
        assert filecmp.cmp(tmp_path / "a" / name, tmp_path / "b" / name, shallow=False), name
    assert not filecmp.cmp(tmp_path / "a" / "frames" / "000000.npz",
                           tmp_path / "c" / "frames" / "000000.npz", shallow=False)


def _points_at_the_robots_place(ds: Dataset, i: int) -> int:
    """Points above the floor within 0.8 m of where the robot stands (frame i's truth)."""
    f, lab = ds.frame(i), ds.label(i)
    T_map_world = T_from_list(lab.extra["truth"]["T_map_world"])
    T_map_base = T_from_list(lab.extra["truth"]["T_map_base"])
    pts = transform_points(T_map_world @ f.T_world_camera, ds.sensor.points(f.depth))
    near = np.linalg.norm(pts[:, :2] - T_map_base[:2, 3], axis=1) < 0.8
    return int((near & (pts[:, 2] > 0.15)).sum())


def test_decoys_stand_where_the_robot_would_be(tmp_path):
    # The same rooms (the decoy is drawn after everything else): with the decoy the robot's
    # empty place is occupied, without it that place is bare floor. Within the long-throw
    # range (synth-3's default distances reach past it, where nothing is counted).
    cfg = dict(p_robot_absent=1.0, frames_per_sequence=2, p_look_away=0.0, p_partial=0.0,
               distance_m=(0.9, 4.0))
    generate(tmp_path / "with", 6, seed=3, cfg=SynthConfig(p_decoy=1.0, **cfg))
    generate(tmp_path / "without", 6, seed=3, cfg=SynthConfig(**cfg))
    with_, without = Dataset(tmp_path / "with"), Dataset(tmp_path / "without")
    for i in range(0, 6, 2):  # the first frame of each sequence: the decoy's own pose
        assert with_.label(i).status == NO_ROBOT
        assert with_.label(i).extra["scene"]["decoys"] == 1
        assert "decoys" not in without.label(i).extra["scene"]
        assert _points_at_the_robots_place(with_, i) > 100
        assert _points_at_the_robots_place(without, i) < 20


def test_arm_moves_within_its_limits_and_a_real_lens_renders(tmp_path) -> None:
    """--arm random: joints recorded per frame, inside the URDF's limits, changing within a
    sequence; --lut: the dataset's sensor is the given lens."""
    from pathlib import Path

    from robocal.model.dataset import Dataset
    from robocal.model.synth import SynthConfig, generate

    lut = Path(__file__).parents[1] / "model" / "lenses" / "hl2_longthrow_uv2xy_hl2ss.npy"
    out = tmp_path / "arm"
    generate(out, 3, seed=4, cfg=SynthConfig(arm="random", p_robot_absent=0.0,
                                             frames_per_sequence=3), lut=lut)
    ds = Dataset(out)
    np.testing.assert_array_equal(ds.sensor.lut, np.load(lut))
    joints = [ds.label(f).extra["joints"] for f in ds.ids]
    limits = {f"lbr_iiwa_joint_{i}": lim for i, lim in
              enumerate([2.967, 2.094, 2.967, 2.094, 2.967, 2.094, 3.054], start=1)}
    for q in joints:
        assert set(q) == set(limits)
        assert all(abs(v) <= limits[k] + 1e-6 for k, v in q.items())
    assert any(abs(joints[0][k] - joints[-1][k]) > 0.05 for k in limits)  # it moved
    # Not the preset's lens any more: a client must send the LUT, not the preset's name.
    assert ds.sensor.preset is None


def test_partial_sequences_aim_further_off_the_robot_as_asked() -> None:
    from robocal.model.profiles import load_profile
    from robocal.model.synth import plan_sequence

    prof = load_profile("husky_iiwa")

    def off_axis_deg(cfg: SynthConfig, seed: int) -> float:
        """Mean angle between the camera's optical axis and the robot's box centre."""
        plan = plan_sequence(np.random.default_rng(seed), cfg, prof, 5.0, 10)
        out = []
        for T_mb, T_mc in zip(plan.robot_poses, plan.camera_poses, strict=True):
            c = T_mb[:3, :3] @ prof.box_center_base + T_mb[:3, 3]
            ray = (c - T_mc[:3, 3]) / np.linalg.norm(c - T_mc[:3, 3])
            out.append(np.degrees(np.arccos(np.clip(ray @ T_mc[:3, 2], -1, 1))))
        return float(np.mean(out))

    # The defaults, spelt out, draw the same plan: sets rendered before are unchanged.
    for seed in range(5):
        a = plan_sequence(np.random.default_rng(seed), SynthConfig(), prof, 5.0, 10)
        b = plan_sequence(np.random.default_rng(seed), SynthConfig(partial_aim_sigma_m=0.7),
                          prof, 5.0, 10)
        assert all(np.array_equal(x, y) for x, y in zip(a.camera_poses, b.camera_poses,
                                                        strict=True))
    centred = [off_axis_deg(SynthConfig(p_partial=0.0, p_look_away=0.0), s) for s in range(40)]
    wide = [off_axis_deg(SynthConfig(p_partial=1.0, partial_aim_sigma_m=1.5, p_look_away=0.0), s)
            for s in range(40)]
    assert np.median(wide) > 2 * np.median(centred) and np.median(wide) > 15.0


def test_look_down_sequences_pitch_the_headset_as_asked_and_leave_other_sets_unchanged() -> None:
    from robocal.model.profiles import load_profile
    from robocal.model.synth import plan_sequence

    prof = load_profile("husky_iiwa")
    # Off (the default), nothing more is drawn: the plans are those the generator drew before
    # the option existed (sums of their poses, recorded at 58153f0), so earlier sets stay the
    # same whatever its other settings.
    before = {0: (37.357251936, 41.702896597), 1: (29.712761186, 26.490425819),
              2: (11.188949192, 51.465039071)}
    for seed, (cams, robots) in before.items():
        for cfg in (SynthConfig(), SynthConfig(look_down_pitch_deg=(60.0, 70.0))):
            plan = plan_sequence(np.random.default_rng(seed), cfg, prof, 5.0, 10)
            assert sum(T.sum() for T in plan.camera_poses) == pytest.approx(cams, abs=1e-8)
            assert sum(T.sum() for T in plan.robot_poses) == pytest.approx(robots, abs=1e-8)
            assert "look_down_deg" not in plan.extra
    cfg = SynthConfig(p_look_down=1.0, look_down_pitch_deg=(40.0, 50.0), look_down_yaw_deg=30.0,
                      p_look_away=0.0)
    for seed in range(20):
        plan = plan_sequence(np.random.default_rng(seed), cfg, prof, 5.0, 6)
        pitch, yaw_off = plan.extra["look_down_deg"]
        assert 40.0 <= pitch <= 50.0 and abs(yaw_off) <= 30.0
        for T_map_base, T_map_cam in zip(plan.robot_poses, plan.camera_poses, strict=True):
            axis = T_map_cam[:3, 2]  # the optical axis in the map (z up)
            assert np.degrees(np.arcsin(-axis[2])) == pytest.approx(pitch, abs=0.01)
            p_map = transform_points(T_map_base, prof.box_center_base[None])[0]
            to_robot = np.arctan2(*(p_map - T_map_cam[:3, 3])[1::-1])
            off = np.degrees(wrap_angle(np.arctan2(axis[1], axis[0]) - to_robot))
            assert off == pytest.approx(yaw_off, abs=0.01)
            # The headset is still at head height.
            assert cfg.head_height_m[0] - 0.03 <= T_map_cam[2, 3] <= cfg.head_height_m[1] + 0.03
    with pytest.raises(ValueError, match="look_down_pitch_deg"):
        SynthConfig(look_down_pitch_deg=(30.0, 90.0))
