"""synth-3's realism: the time-of-flight model on analytic distance images (a pinhole, planar
sensor: the model is not HoloLens-only), and people, occluders and determinism in rendered
sequences."""

from __future__ import annotations

import filecmp
from dataclasses import replace

import numpy as np
import pytest

from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import T_from_list, inv_T, transform_points
from robocal.model.profiles import load_profile
from robocal.model.synth import (
    Scene,
    SynthConfig,
    ToFState,
    generate,
    make_sensor,
    render_sequence,
    tof_artefacts,
)

# Only the effect under test: no random dropouts, dark patches or flying pixels.
QUIET = SynthConfig(p_dropout=0.0, n_dark_patches=(0, 0), p_flying=0.0)
# No noise and no power limits either: what is left is the multipath bias.
NOISELESS = replace(QUIET, noise_sigma0_m=0.0, noise_sigma_power_m=0.0, min_power=0.0,
                    saturation_power=np.inf)


def pinhole(w: int = 160, h: int = 120, f: float = 120.0) -> Sensor:
    return Sensor.from_intrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2, depth_kind="planar",
                                  max_return_m=7.5)


def state(albedo_by_id: list[float], seed: int = 0, cut: float = np.inf) -> ToFState:
    return ToFState(np.array([0.5, *albedo_by_id]), gain=1.0, range_cut_m=cut,
                    rng=np.random.default_rng(seed))


def rays(sensor: Sensor) -> np.ndarray:
    r = np.concatenate([sensor.lut, np.ones(sensor.lut.shape[:2] + (1,))], axis=-1)
    return r / np.linalg.norm(r, axis=-1, keepdims=True)


def metres(depth: np.ndarray) -> np.ndarray:
    return np.where(depth > 0, depth * 0.001, np.nan)


def test_dark_far_surfaces_drop_out_and_scatter_more_than_bright_near_ones() -> None:
    sens = pinhole()
    # Left half: a dark surface 4 m away (id 0); right half: a bright one at 1.5 m (id 1).
    # Constant radial distance: each faces the sensor.
    dist = np.where(np.arange(sens.width) < sens.width // 2, 4.0, 1.5) \
        * np.ones((sens.height, 1))
    ids = (np.arange(sens.width) >= sens.width // 2).astype(np.int64) * np.ones(
        (sens.height, 1), dtype=np.int64)
    depth = tof_artefacts(dist.astype(np.float32), sens, QUIET, np.random.default_rng(1),
                          ids=ids, state=state([0.06, 0.6]))
    dark, bright = depth[:, :70], depth[:, 90:]
    assert (dark == 0).mean() > 0.3  # power 0.03: between min_power and twice it
    assert (bright == 0).mean() == 0.0
    err_dark = metres(dark) - 4.0
    err_bright = metres(bright) - 1.5
    assert np.nanstd(err_dark) > 3 * np.nanstd(err_bright)
    # The basic model knows no albedo: neither side drops out.
    basic = tof_artefacts(dist.astype(np.float32), sens, replace(QUIET, tof="basic"),
                          np.random.default_rng(1), ids=ids, state=state([0.06, 0.6]))
    assert (basic == 0).mean() == 0.0


def test_saturation_removes_near_bright_pixels_only() -> None:
    sens = pinhole(64, 48, 50.0)
    dist = np.full((48, 64), 0.45, dtype=np.float32)
    for albedo, lost in ((0.9, True), (0.2, False)):
        depth = tof_artefacts(dist, sens, QUIET, np.random.default_rng(2),
                              ids=np.zeros((48, 64), dtype=np.int64), state=state([albedo]))
        assert bool((depth == 0).all()) is lost and bool((depth == 0).any()) is lost


def test_multipath_reads_a_concave_corner_too_far_and_leaves_a_flat_wall() -> None:
    sens = pinhole()
    r = rays(sens)
    # Camera frame (y down): a wall at z = 3 m meeting the floor 1.2 m below the camera.
    t_wall = 3.0 / r[..., 2]
    t_floor = np.where(r[..., 1] > 1e-6, 1.2 / np.maximum(r[..., 1], 1e-6), np.inf)
    corner = np.minimum(t_wall, t_floor).astype(np.float32)
    ids = np.zeros(corner.shape, dtype=np.int64)
    depth = tof_artefacts(corner, sens, NOISELESS, np.random.default_rng(3), ids=ids,
                          state=state([0.6]))
    bias = metres(depth) - corner
    near = np.abs(t_wall - t_floor) / corner < 0.02  # within a few pixels of the junction
    far_up = r[..., 1] < -0.25  # the wall well above the corner
    assert near.sum() > 50 and far_up.sum() > 50
    assert np.nanmean(bias[near]) > 0.01  # reads centimetres too far
    assert np.nanmax(bias) <= NOISELESS.multipath_max_m + 0.001
    assert np.abs(np.nanmean(bias[far_up])) < 0.001
    # A flat wall alone: no bias anywhere (quantisation aside).
    wall = t_wall.astype(np.float32)
    flat = tof_artefacts(wall, sens, NOISELESS, np.random.default_rng(3), ids=ids,
                         state=state([0.6]))
    assert np.nanmax(np.abs(metres(flat) - wall)) <= 0.0006


def test_returns_fade_out_past_the_range_cut() -> None:
    sens = pinhole(200, 40, 100.0)
    # Distance rising across the image, 2.5 m to 4.5 m, in steps no edge detector sees.
    dist = np.broadcast_to(np.linspace(2.5, 4.5, 200), (40, 200)).astype(np.float32)
    depth = tof_artefacts(dist, sens, QUIET, np.random.default_rng(4),
                          ids=np.zeros(dist.shape, dtype=np.int64), state=state([0.9], cut=3.0))
    lost = (depth == 0).mean(axis=0)
    col = lambda d: int(round((d - 2.5) / 2.0 * 199))  # noqa: E731
    assert lost[:col(2.95)].mean() < 0.01
    assert 0.3 < lost[col(3.4):col(3.6)].mean() < 0.7
    assert lost[col(4.1):].mean() > 0.99


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene(load_profile("husky_iiwa"), make_sensor("hl2_longthrow"), SynthConfig())


def test_people_move_from_frame_to_frame_and_have_human_heights(scene: Scene) -> None:
    for walking, lo, hi in ((1.0, 0.05, 0.4), (0.0, 1e-4, 0.05)):
        scene.cfg = SynthConfig(n_people=(3, 3), p_walking=walking, p_occluder=0.0)
        torsos: list[list[np.ndarray]] = []
        for _frame, label in render_sequence(scene, 0, 5, 2, 0):
            assert len(label.extra["people"]) == label.extra["scene"]["people"] >= 2
            torsos.append([np.array(scene.p.getBasePositionAndOrientation(
                q.bodies["torso"], physicsClientId=scene.cid)[0]) for q in scene.people])
        moved = np.linalg.norm(np.array(torsos[1]) - np.array(torsos[0]), axis=1)
        assert np.all((moved > lo) & (moved < hi)), (walking, moved)
        for q in scene.people:
            head = scene.p.getBasePositionAndOrientation(q.bodies["head"],
                                                         physicsClientId=scene.cid)[0]
            assert 1.45 < head[2] + q.dims.head_r < 2.0


def test_robot_parts_get_their_own_albedo_ranges(scene: Scene) -> None:
    scene.cfg = SynthConfig()
    next(render_sequence(scene, 1, 5, 1, 0))
    tof = ToFState.draw(scene, scene.sensor, scene.cfg, np.random.default_rng(0))
    (husky, _, _), (iiwa, _, _) = scene.robot_parts
    assert 0.06 <= tof.albedo[husky + 1] <= 0.2
    assert 0.45 <= tof.albedo[iiwa + 1] <= 0.85


def test_an_occluder_hides_part_of_the_robot_never_all_of_it(scene: Scene) -> None:
    scene.cfg = SynthConfig(p_occluder=1.0, p_robot_absent=0.0, p_look_away=0.0,
                            p_partial=0.0, distance_m=(2.5, 4.0), n_people=(0, 0))
    p, cid = scene.p, scene.cid
    totals = np.zeros(2)
    placed = 0
    for seq in range(4):
        with_occ, without = [], []
        for frame, label in render_sequence(scene, seq, 9, 3, 0):
            if label.extra["scene"]["occluder"] == "none":
                break
            T_map_camera = T_from_list(label.extra["truth"]["T_map_world"]) \
                @ frame.T_world_camera
            robot = list(scene.robot_ids)
            with_occ.append(int(frame.robot_mask.sum()))
            # The same scene, the same moment, with the occluder taken away.
            saved = [p.getBasePositionAndOrientation(b, physicsClientId=cid)
                     for b in scene.occluders]
            for body in scene.occluders:
                p.resetBasePositionAndOrientation(body, [0, 0, -50], [0, 0, 0, 1],
                                                  physicsClientId=cid)
            without.append(int(np.isin(scene.render(T_map_camera)[1], robot).sum()))
            for body, (pos, orn) in zip(scene.occluders, saved, strict=True):
                p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=cid)
        if with_occ:
            placed += 1
            assert min(without) > 0  # the robot is in view
            assert max(with_occ) > 0, "the whole robot hidden for the whole sequence"
            assert all(a <= b for a, b in zip(with_occ, without, strict=True))
            totals += [sum(with_occ), sum(without)]
    assert placed >= 2
    assert totals[0] < 0.9 * totals[1], totals


def test_the_crowd_stands_right_beside_the_robot_and_never_in_it(scene: Scene) -> None:
    scene.cfg = SynthConfig(p_crowded=1.0, p_robot_absent=0.0, p_look_away=0.0,
                            p_partial=0.0, p_occluder=0.0, distance_m=(2.0, 3.5))
    prof = scene.profile
    kinds: list[str] = []
    near = 0
    for seq in range(6):
        for k, (frame, label) in enumerate(render_sequence(scene, seq, 21, 3, 0)):
            if k == 0:
                kinds += label.extra["scene"]["crowd"]
            T_map_camera = T_from_list(label.extra["truth"]["T_map_world"]) \
                @ frame.T_world_camera
            T_map_base = T_from_list(label.extra["truth"]["T_map_base"])
            dist, ids = scene.render(T_map_camera)
            hit = np.isin(ids, scene.crowd) & np.isfinite(dist)
            if not hit.any():
                continue
            p_camera = rays(scene.sensor)[hit] * dist[hit, None]
            p_base = transform_points(inv_T(T_map_base) @ T_map_camera, p_camera)
            lo = prof.box_center_base - prof.box_size / 2
            hi = prof.box_center_base + prof.box_size / 2
            # How far each crowd point lies outside the robot's box, in its footprint.
            out = np.maximum(np.maximum(lo[:2] - p_base[:, :2], p_base[:, :2] - hi[:2]), 0)
            gap = np.linalg.norm(out, axis=1)
            assert gap.min() > 0.0, "a crowd object inside the robot's box"
            near += gap.min() < 0.45
    assert len(kinds) >= 6 and len(set(kinds)) >= 3, kinds
    assert near >= 6  # frames in which something stands within 45 cm of the robot's box


def test_same_seed_identical_files_with_every_new_feature_on(tmp_path) -> None:
    cfg = SynthConfig(frames_per_sequence=2, n_people=(2, 2), p_occluder=1.0,
                      n_shelves=(1, 1), n_carts=(1, 1), distance_m=(2.5, 4.0), p_crowded=1.0)
    for name in ("a", "b"):
        generate(tmp_path / name, 4, seed=13, cfg=cfg)
    files = sorted(f.relative_to(tmp_path / "a") for f in (tmp_path / "a").rglob("*")
                   if f.is_file())
    assert len(files) == 2 + 2 * 4
    for name in files:
        assert filecmp.cmp(tmp_path / "a" / name, tmp_path / "b" / name, shallow=False), name
