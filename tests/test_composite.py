"""Real backgrounds (model/composite.py): real negatives and the robot composited into real
depth, on the one real TUM frame in tests/data (a clone alone runs these)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from robocal.cli import app
from robocal.geometry.boxes import points_in_box
from robocal.model import composite as C
from robocal.model.dataset import LABELLED, NO_ROBOT, Dataset
from robocal.model.profiles import load_profile

FRAME = Path(__file__).parent / "data" / "tum_fr1_plant_one_frame.npz"


@pytest.fixture(scope="module")
def real_file() -> C.RealFile:
    return C.real_file_from_npz(FRAME, "tum_fr1_plant")


@pytest.fixture(scope="module")
def composites(real_file: C.RealFile) -> list[C.Composite]:
    with C.Compositor(real_file, load_profile("husky_iiwa")) as comp:
        out = [comp.place(0, np.random.default_rng([7, k])) for k in range(3)]
    assert all(c is not None for c in out)
    return out  # type: ignore[return-value]


@pytest.fixture(scope="module")
def real_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real-data folder holding only the plant file: the one frame, as frame 0 (train)."""
    d = tmp_path_factory.mktemp("real")
    shutil.copy(FRAME, d / "tum_fr1_plant.npz")
    return d


def test_the_floor_is_found_and_level(real_file: C.RealFile) -> None:
    floor = C.frame_floor(real_file, 0, C.CompositeConfig())
    assert floor is not None
    up = real_file.T_world_camera[0][:3, :3].T @ np.array([0.0, 1.0, 0.0])
    assert np.degrees(np.arccos(floor[:3] @ up)) < 5.0  # the floor is level with gravity
    # The full file's own fit for this frame (tum_fr1_plant.npz, frame 33): h = 0.992 m.
    assert floor[3] == pytest.approx(0.992, abs=0.05)


def test_box_holds_the_robot_pixels(composites: list[C.Composite],
                                    real_file: C.RealFile) -> None:
    """Round trip: the label, mapped into the upright frame as training sees it, holds the
    robot's (noisy) pixels and is where the placement put the robot."""
    prof = load_profile("husky_iiwa")
    sens = real_file.sensor
    for c in composites:
        ds_like = _dataset_of(c, real_file)
        s = ds_like.sample(0)
        assert s.boxes.shape == (1, 7)
        robot_depth = np.where(c.robot_mask, c.depth, 0)
        T_uc = np.linalg.inv(s.T_world_upright) @ c.T_world_camera
        pts = sens.points(robot_depth).astype(np.float64) @ T_uc[:3, :3].T + T_uc[:3, 3]
        box = s.boxes[0].copy()
        box[3:6] += 0.10  # sensor noise at the silhouette, and the arm may leave the box
        inside = points_in_box(pts, box).mean()
        # The arm moves (random joints) but the box is the base's: most of it is the Husky.
        assert inside > 0.75
        # The box centre is the placement's truth.
        truth = c.T_world_base[:3, :3] @ prof.box_center_base + c.T_world_base[:3, 3]
        center_u = np.linalg.inv(s.T_world_upright) @ np.array([*truth, 1.0])
        np.testing.assert_allclose(box[:3], center_u[:3], atol=1e-6)


def _dataset_of(c: C.Composite, rf: C.RealFile) -> Dataset:
    """A one-frame dataset written the way write_composites writes it."""
    import tempfile

    root = Path(tempfile.mkdtemp()) / "ds"
    ds = Dataset.create(root, rf.sensor, load_profile("husky_iiwa"))
    C.write_composite(ds, rf, 0, 0, c)
    return Dataset(root)


def test_robot_stands_on_the_real_floor(composites: list[C.Composite],
                                        real_file: C.RealFile) -> None:
    sens = real_file.sensor
    for c in composites:
        floor = np.asarray(c.placement["floor_plane_cam"])
        pts = sens.points(np.where(c.robot_mask, c.depth, 0)).astype(np.float64)
        height = pts @ floor[:3] + floor[3]  # above the real floor
        # The base's origin is on the floor; its lowest visible points are near it unless the
        # wheels are hidden (then they are higher, never below).
        assert np.percentile(height, 1) > -0.05
        T_cb = np.linalg.inv(c.T_world_camera) @ c.T_world_base
        assert abs(T_cb[:3, 3] @ floor[:3] + floor[3]) < 1e-6  # the base is on the plane
        assert T_cb[:3, 2] @ floor[:3] == pytest.approx(1.0, abs=1e-9)  # upright on it
    # At least one placement shows its wheels on the floor.
    lows = [np.percentile(sens.points(np.where(c.robot_mask, c.depth, 0)).astype(float)
                          @ np.asarray(c.placement["floor_plane_cam"])[:3]
                          + c.placement["floor_plane_cam"][3], 1) for c in composites]
    assert min(lows) < 0.05


def test_occlusion_is_correct(composites: list[C.Composite], real_file: C.RealFile) -> None:
    real = real_file.depth[0]
    for c in composites:
        m = c.robot_mask
        # Where the robot shows, it is nearer than the real surface, or the real sensor saw
        # nothing there (a robot pixel dropped out in front reads 0).
        assert np.all((real[m] == 0) | (c.depth[m] < real[m]) | (c.depth[m] == 0))
        # Elsewhere the real frame is untouched, but for the projector's shadow (0) that the
        # robot casts on what is behind it.
        changed = ~m & (c.depth != real)
        assert np.all(c.depth[changed] == 0)
        assert changed.sum() < 0.2 * m.sum()
        # Nothing is drawn in the sensor's dead border.
        assert not np.any(m & ~real_file.live_area)
    # The robot is hidden somewhere by a real surface in front of it in at least one of them.
    assert any(c.placement["rendered_pixels"] > c.robot_mask.sum() for c in composites)


def test_robot_pixels_are_noisy(composites: list[C.Composite]) -> None:
    """Not cleaner than the background: Kinect-like steps and dropouts on the robot."""
    c = max(composites, key=lambda c: c.visible_points)
    d = c.depth[c.robot_mask]
    assert np.mean(d == 0) > 0.002  # some dropouts
    assert c.visible_points >= C.CompositeConfig().min_visible_points


def test_negatives_are_upright(real_dir: Path, tmp_path: Path) -> None:
    s = C.write_real_negatives(tmp_path / "neg", real_dir, "train")
    assert s["datasets"]["tum_fr1_plant"]["frames"] == 1
    assert "tum_fr1_xyz" in s["left_out"]  # not in this folder: recorded, not fatal
    ds = Dataset(tmp_path / "neg" / "tum_fr1_plant")
    lab = ds.label(0)
    assert lab is not None and lab.status == NO_ROBOT and lab.source == "real"
    assert ds.world_up == (0.0, 1.0, 0.0)
    pts = ds.sample(0).points
    # The floor is the bottom of the upright cloud: a dense slab ~1 m below the camera.
    z = pts[:, 2]
    assert np.percentile(z, 1) == pytest.approx(-0.99, abs=0.06)
    low = pts[z < np.percentile(z, 1) + 0.05]
    n = np.linalg.svd(low - low.mean(axis=0))[2][2]
    assert abs(n[2]) > np.cos(np.radians(5))  # the floor is level: up is +z


def test_write_composites_deterministic(real_dir: Path, tmp_path: Path) -> None:
    a = C.write_composites(tmp_path / "a", real_dir, "train", per_frame=1, seed=3)
    b = C.write_composites(tmp_path / "b", real_dir, "train", per_frame=1, seed=3)
    assert a["frames"] == b["frames"] == 1
    for f in sorted((tmp_path / "a" / "tum_fr1_plant").rglob("*.*")):
        rel = f.relative_to(tmp_path / "a")
        if rel.name != "meta.json":
            assert f.read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    ds = Dataset(tmp_path / "a" / "tum_fr1_plant")
    lab = ds.label(0)
    assert lab is not None and lab.status == LABELLED and len(lab.robots) == 1
    assert lab.extra["real_file"] == "tum_fr1_plant.npz" and "joints" in lab.extra
    # Held out: the frame is train-only here, so nothing; an existing output is refused.
    assert C.write_composites(tmp_path / "h", real_dir, "heldout")["frames"] == 0
    with pytest.raises(FileExistsError):
        C.write_composites(tmp_path / "a", real_dir, "train", per_frame=1, seed=3)


def test_split_is_disjoint() -> None:
    names = np.array([f"task_{t}_4s/depth/{i:06d}.png" for t in (1, 2, 3) for i in range(5)])
    for src in C.SPLITS:
        n = 160 if src.name != "hrt1" else len(names)
        sel = src.select(n, names)
        assert not set(sel["train"]) & set(sel["heldout"]), src.name
    hrt = C.SPLITS[2].select(len(names), names)
    assert all(names[i].startswith("task_3") for i in hrt["heldout"])


def test_train_splits_once_more_into_fit_and_val() -> None:
    names = np.array([f"task_{t}_4s/depth/{i:06d}.png" for t in (1, 2, 3) for i in range(5)])
    for src in C.SPLITS:
        n = 160 if src.name != "hrt1" else len(names)
        sel = src.select(n, names)
        fit, val = set(sel["train-fit"]), set(sel["train-val"])
        assert not fit & val and fit | val == set(sel["train"]), src.name
        assert not val & set(sel["heldout"]), src.name
        if sel["train"]:  # a recording with training frames keeps some back, not all
            assert fit and val, src.name
    # One stretch at each recording's end of train, never interleaved; HRT1 by task.
    xyz = C.SPLITS[0].select(160, None)
    assert xyz["train-val"] == list(range(80, 100))
    assert C.SPLITS[1].select(42, None)["train-val"] == list(range(20, 26))
    hrt = C.SPLITS[2].select(len(names), names)
    assert all(names[i].startswith("task_2") for i in hrt["train-val"])
    assert all(names[i].startswith("task_1") for i in hrt["train-fit"])


def test_bad_input(real_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown split"):
        C.write_real_negatives(tmp_path / "x", real_dir, "test")
    runner = CliRunner()
    r = runner.invoke(app, ["composite", "--out", str(tmp_path / "o"), "--split", "test",
                            "--real", str(real_dir)])
    assert r.exit_code == 2 and "test" in r.output
    r = runner.invoke(app, ["composite", "--out", str(tmp_path / "o"), "--real",
                            str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "no such directory" in r.output
    assert len(r.output.strip().splitlines()) == 1
    r = runner.invoke(app, ["composite", "--out", str(tmp_path / "o"), "--real", str(real_dir),
                            "--kind", "negatives"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "o" / "tum_fr1_plant" / "meta.json").is_file()


def test_box_in_view_keeps_the_whole_robot_in_the_image(real_file: C.RealFile) -> None:
    """min_box_in_view 1: every corner of the robot's box projects into the image (a user
    looking at the robot), where the default lets the frame's edge cut it."""
    prof = load_profile("husky_iiwa")
    cfg = C.CompositeConfig(min_box_in_view=1.0, attempts=400)
    with C.Compositor(real_file, prof, cfg) as comp:
        placed = [comp.place(0, np.random.default_rng([11, k])) for k in range(2)]
        for c in placed:
            assert c is not None
            T_cam_base = np.linalg.inv(c.T_world_camera) @ c.T_world_base
            assert comp._box_in_view(T_cam_base) == 1.0
    with C.Compositor(real_file, prof) as comp:  # the default: the frame's edge may cut it
        shares = [comp._box_in_view(np.linalg.inv(d.T_world_camera) @ d.T_world_base)
                  for k in range(6) if (d := comp.place(0, np.random.default_rng([12, k])))]
    assert shares and min(shares) < 1.0
