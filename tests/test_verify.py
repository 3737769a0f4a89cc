"""The robot's geometric model, refinement and verification (model/robot_model.py,
model/refine.py), against rendered ground truth; and through a real server, the fused status.

Every check is a round trip against the truth the renderer knows: the model placed at the true
pose explains the rendered depth; perturbed or flipped starts come back to the truth; look-alikes
(a robot-sized cabinet, a Husky without its arm, other robots) and empty rooms never verify; a
robot session locks and a robot-free one never leaves ``searching``.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from robocal.geometry.transforms import inv_T, make_T, rot_z, wrap_angle, yaw_of
from robocal.model.dataset import Dataset
from robocal.model.detector import DEFAULT_WEIGHTS, Detector
from robocal.model.profiles import load_profile
from robocal.model.refine import FitConfig, PoseFitter, _RangeImage
from robocal.model.robot_model import build_robot_model, load_robot_model
from robocal.model.synth import SynthConfig, generate
from robocal.server.settings import Settings
from tests.test_server_helpers import Client, frame_msg, live_server


@pytest.fixture(scope="module")
def profile():
    return load_profile()


@pytest.fixture(scope="module")
def fitter(profile) -> PoseFitter:
    return PoseFitter.for_profile(profile)


@pytest.fixture(scope="module")
def arm_moving(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """Clean frames (no sensor artefacts) of the robot with its arm moving: geometry alone."""
    out = tmp_path_factory.mktemp("verify") / "arm"
    # synth-2's rooms: no person or occluder stands in front of the robot
    generate(out, 8, seed=31, cfg=SynthConfig.synth2(arm="random", artefacts=False,
                                                     p_robot_absent=0.0, p_look_away=0.0,
                                                     p_partial=0.0, frames_per_sequence=4))
    return Dataset(out)


@pytest.fixture(scope="module")
def decoys(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """Robot-free rooms, each with a look-alike where the robot would stand."""
    out = tmp_path_factory.mktemp("verify") / "decoys"
    generate(out, 12, seed=32, cfg=SynthConfig.synth2(p_robot_absent=1.0, p_decoy=1.0,
                                                      frames_per_sequence=2))
    return Dataset(out)


def truth_upright(ds: Dataset, fid: str) -> tuple[np.ndarray, np.ndarray, dict]:
    label = ds.label(fid)
    s = ds.sample(fid, label=label)
    return s.points, inv_T(s.T_world_upright) @ label.robots[0].T_world_base, \
        label.extra["joints"]


def test_model_matches_the_profile_box_and_cache(profile) -> None:
    rm = load_robot_model(profile)
    P, _, moving = rm.surface(None, include_moving=True)
    # ROBOT.md's box was measured from the rendered meshes in the transport pose.
    np.testing.assert_allclose(P.min(axis=0), profile.box_min, atol=0.015)
    np.testing.assert_allclose(P.max(axis=0), profile.box_max, atol=0.015)
    assert 0 < moving.sum() < len(P)  # the arm moves, the Husky does not
    assert set(rm.joint_names()) == {f"lbr_iiwa_joint_{i}" for i in range(1, 8)}
    # The shipped cache is what building gives.
    fresh = build_robot_model(profile)
    Pf, _, _ = fresh.surface(None, include_moving=True)
    assert abs(len(Pf) - len(P)) < 0.02 * len(P)
    with pytest.raises(ValueError, match="no value"):
        rm.surface({"lbr_iiwa_joint_1": 0.0})  # joints given must be complete


def test_model_at_the_truth_explains_the_depth(arm_moving: Dataset, fitter: PoseFitter) -> None:
    """Model (arm posed by the rendered joints) at the true pose: on the measured surface."""
    for fid in arm_moving.ids:
        pts, T_true, joints = truth_upright(arm_moving, fid)
        P, N, arm = fitter._model(joints)[0]
        fit = fitter._verify(pts, fitter._crop(pts, T_true), P, N, T_true, joints,
                             np.eye(4), arm)
        assert fit.coverage > 0.7 and fit.inlier_frac > 0.9 and fit.rmse_m < 0.006, fid
        assert fit.seen_through < 0.05 and fit.verified, fit.reasons


def test_range_image_matches_brute_force() -> None:
    """Each ray cell keeps its nearest return: against a loop over every point."""
    rng = np.random.default_rng(0)
    cloud = np.column_stack([rng.uniform(-1, 1, 4000), rng.uniform(1.5, 4, 4000),
                             rng.uniform(-1, 1, 4000)])
    q = np.column_stack([rng.uniform(-0.8, 0.8, 500), rng.uniform(1, 3, 500),
                         rng.uniform(-0.8, 0.8, 500)])
    img = _RangeImage.about(cloud, q, 0.02, 0.04)

    def cell(p: np.ndarray) -> tuple[int, int] | None:
        g = img.B.T @ p
        if g[2] <= 1e-6:
            return None
        c = np.floor((g[:2] / g[2] - img.lo) / img.cell).astype(int)
        return (int(c[0]), int(c[1])) if (c >= 0).all() and (c < img.shape).all() else None

    nearest: dict[tuple[int, int], float] = {}
    for p in cloud:
        c = cell(p)
        if c is not None:
            nearest[c] = min(nearest.get(c, np.inf), float(np.linalg.norm(p)))
    diff, hit = img.lookup(q)
    for k, p in enumerate(q):
        want = nearest.get(cell(p))
        assert hit[k] == (want is not None)
        if want is not None:
            assert diff[k] == pytest.approx(want - np.linalg.norm(p), abs=1e-9)
    assert 0.3 < hit.mean() < 1.0  # both cases were tested
    # A plane at a known range: every ray that meets it measures it.
    g = np.arange(-2.0, 2.0, 0.01)
    gx, gz = np.meshgrid(g, g)
    plane = np.column_stack([gx.ravel(), np.full(gx.size, 3.0), gz.ravel()])
    near = q[np.abs(q[:, [0, 2]]).max(axis=1) < 0.5]
    d, h = _RangeImage.about(plane, near, 0.01, 0.02).lookup(near)
    on_plane = near * (3.0 / near[:, 1])[:, None]
    want = np.linalg.norm(on_plane, axis=1) - np.linalg.norm(near, axis=1)
    # within a cell's width at that range (the nearest return in the cell, not on the ray)
    assert h.all() and np.abs(d - want).max() < 0.01 * 3.5
    # Points all round the camera (it stands inside the robot's crop): the window is capped,
    # and the rays behind or beside the axis have no cell rather than a vast grid.
    a = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    ring = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)])
    img = _RangeImage.about(ring * 2.0, ring, 0.006, 0.012)
    assert (img.shape <= 2 * _RangeImage.MAX_TAN / 0.006 + 2).all()
    d, h = img.lookup(ring)
    assert h.any() and not h.all() and np.abs(d[h] - 1.0).max() < 0.05


def _occluded(pts: np.ndarray, T_true: np.ndarray, profile) -> np.ndarray:
    """The cloud with a plank standing 0.4 m in front of the robot, hiding the half of it on
    the camera's left: the robot's points there moved along their rays onto the plank."""
    local = (pts - T_true[:3, 3]) @ T_true[:3, :3]
    robot = (local >= np.asarray(profile.box_min) - 0.02).all(axis=1) & \
        (local <= np.asarray(profile.box_max) + 0.02).all(axis=1) & (local[:, 2] > 0.04)
    az = np.arctan2(pts[:, 1], pts[:, 0])
    left = robot & (az > np.median(az[robot]))
    r = np.linalg.norm(pts, axis=1)
    out = pts.copy()
    out[left] *= ((r[robot].min() - 0.4) / r[left])[:, None]
    return out


@pytest.mark.parametrize("joints_sent", [False, True])
def test_an_occluder_in_front_hides_the_robot_and_does_not_refute_it(
        arm_moving: Dataset, fitter: PoseFitter, profile, joints_sent: bool) -> None:
    """Furniture or a person in front of the robot hides part of it: verification asks the
    rest (before 2026-12-18 every hidden ray counted against coverage, and the fit pulled the
    hidden part of the model towards the occluder)."""
    old = PoseFitter(fitter.model, FitConfig(occluders_hide=False), box_min=profile.box_min,
                     box_max=profile.box_max)
    rng = np.random.default_rng(1)
    verified = {"old": 0, "new": 0}
    for fid in arm_moving.ids:
        pts, T_true, joints = truth_upright(arm_moving, fid)
        pts = _occluded(pts, T_true, profile)
        q = joints if joints_sent else None
        P, N, arm = fitter._model(q)[0]
        at_truth = fitter._verify(pts, fitter._crop(pts, T_true), P, N, T_true, q,
                                  np.eye(4), arm)
        before = old._verify(pts, old._crop(pts, T_true), P, N, T_true, q, np.eye(4), arm)
        assert at_truth.hidden > 50 and before.hidden == 0, fid
        assert before.coverage < at_truth.coverage - 0.1, fid
        d = rng.normal(size=2)
        d = 0.15 * d / np.linalg.norm(d)
        T0 = make_T(rot_z(yaw_of(T_true[:3, :3]) + np.radians(25)),
                    T_true[:3, 3] + [d[0], d[1], 0.0])
        for name, f in (("old", old), ("new", fitter)):
            fit = f.fit(pts, T0, q)
            err = np.linalg.norm(fit.T_upright_base[:3, 3] - T_true[:3, 3])
            yaw = abs(wrap_angle(yaw_of(fit.T_upright_base[:3, :3]) - yaw_of(T_true[:3, :3])))
            if fit.verified:  # a verified pose is a correct one, whatever the rule
                assert err < 0.015 and np.degrees(yaw) < 1.0, (name, fid, err, np.degrees(yaw))
                verified[name] += 1
    # Measured (seed 31): old 0 of 8 either way; new 7 of 8 without joints, 6 with (with
    # joints the box is the arm's whole reach, and the plank stands partly inside it).
    assert verified["new"] >= 5 and verified["old"] <= 2, verified


@pytest.mark.parametrize("joints_sent", [False, True])
def test_clutter_inside_the_robots_box_still_refutes(arm_moving: Dataset, fitter: PoseFitter,
                                                      profile, joints_sent: bool) -> None:
    """A nearer return inside the box is something where the robot would stand (a cabinet
    round the model): it counts against coverage, as before."""
    for fid in arm_moving.ids[:4]:
        pts, T_true, joints = truth_upright(arm_moving, fid)
        local = (pts - T_true[:3, 3]) @ T_true[:3, :3]
        robot = (local >= np.asarray(profile.box_min) - 0.02).all(axis=1) & \
            (local <= np.asarray(profile.box_max) + 0.02).all(axis=1) & (local[:, 2] > 0.04)
        # Every robot point moved 15 cm towards the camera: still inside the box (grown by
        # the margin), 15 cm in front of the model.
        out = pts.copy()
        r = np.linalg.norm(pts[robot], axis=1)
        out[robot] *= ((r - 0.15) / r)[:, None]
        q = joints if joints_sent else None
        P, N, arm = fitter._model(q)[0]
        fit = fitter._verify(out, fitter._crop(out, T_true), P, N, T_true, q, np.eye(4), arm)
        # Counted, not hidden: the rays stay measured and not on the surface.
        assert fit.hidden < 0.2 * fit.visible, (fid, fit.hidden, fit.visible)
        assert not fit.verified and fit.coverage < 0.3, (fid, fit.coverage, fit.hidden)


@pytest.mark.parametrize("joints_sent", [False, True])
def test_refinement_recovers_the_truth(arm_moving: Dataset, fitter: PoseFitter,
                                       joints_sent: bool) -> None:
    """From starts 15 cm and 25 degrees off, and from the heading turned round."""
    rng = np.random.default_rng(0)
    for fid in arm_moving.ids:
        pts, T_true, joints = truth_upright(arm_moving, fid)
        for flip in (0.0, np.pi):
            d = rng.normal(size=2)
            d = 0.15 * d / np.linalg.norm(d)
            T0 = make_T(rot_z(yaw_of(T_true[:3, :3]) + np.radians(25) + flip),
                        T_true[:3, 3] + [d[0], d[1], 0.0])
            fit = fitter.fit(pts, T0, joints if joints_sent else None)
            err = np.linalg.norm(fit.T_upright_base[:3, 3] - T_true[:3, 3])
            yaw = abs(wrap_angle(yaw_of(fit.T_upright_base[:3, :3]) - yaw_of(T_true[:3, :3])))
            assert err < 0.01 and np.degrees(yaw) < 0.7 and fit.verified, (fid, flip, err)
            # The uncertainty is a proper covariance and small for a good fit.
            assert np.all(np.linalg.eigvalsh(fit.cov) > 0) and fit.cov[0, 0] < 0.01**2


def test_look_alikes_and_empty_rooms_never_verify(decoys: Dataset, fitter: PoseFitter) -> None:
    # Version 1, a detector known to fire on look-alikes: the shipped one (version 3) seldom
    # does, and verification must be tested on the detections it has to refute.
    det = Detector.load(DEFAULT_WEIGHTS.with_name("husky_iiwa-v1.pt"))
    tried = 0
    for fid in decoys.ids:
        s = decoys.sample(fid)
        for d in det.detect(s.points)[:3]:
            fit = fitter.fit(s.points, d.T_upright_base)
            assert not fit.verified, (fid, d.score, fit.fit_dict)
            tried += 1
    assert tried >= 5  # the detector did fire on the decoys: the test tested something


def test_a_robot_session_locks_and_a_robot_free_one_keeps_searching(
        arm_moving: Dataset, decoys: Dataset) -> None:
    """Through a real server and websocket: the fused status per PROTOCOL.md."""

    async def stream(ds: Dataset, ids: list[str]) -> list[dict]:
        c = await Client.open(srv.ws)
        await c.hello(sensor={"preset": "hl2_longthrow"}, world_up=[0, 1, 0])
        out = []
        for k, fid in enumerate(ids):
            await c.send(frame_msg(ds.frame(fid), seq=k))
            out.append(await c.recv(timeout=60))
        await c.close()
        return out

    settings = Settings(device="cpu", lock_min_frames=4, search_min_frames=2)
    with live_server(settings) as srv:
        seq = [f for f in arm_moving.ids if arm_moving.frame(f).sequence
               == arm_moving.frame(arm_moving.ids[0]).sequence]
        # The same sequence twice over: one headset session, the robot in view throughout.
        robot = asyncio.run(stream(arm_moving, seq * 5))
        empty = asyncio.run(stream(decoys, decoys.ids))
    status = [r["calibration"]["fused"]["status"] for r in robot]
    assert status[0] == "searching" and status[-1] == "locked"
    last = robot[-1]["calibration"]["fused"]
    truth = arm_moving.label(seq[0]).extra["truth"]
    T_err = np.asarray(last["T_map_world"]).reshape(4, 4) @ inv_T(
        np.asarray(truth["T_map_world"]).reshape(4, 4))
    assert np.linalg.norm(T_err[:3, 3]) < 0.3 and last["sigma_t_m"] < 0.05
    for r in empty:
        assert not any(d["verified"] for d in r["detections"])
        assert r["calibration"]["fused"]["status"] == "searching"
        assert r["calibration"]["fused"].get("T_map_world") is None


def test_profile_of_ones_own_robot_gets_its_model(tmp_path: Path, profile) -> None:
    """A profile JSON elsewhere: its model is built on first use and cached beside it."""
    own = tmp_path / "my_robot.json"
    d = profile.to_dict()
    d["name"] = "my_robot"
    d["parts"] = d["parts"][:1]  # the Husky alone
    import json

    own.write_text(json.dumps(d))
    rm = load_robot_model(load_profile(str(own)))
    assert (tmp_path / "my_robot.model.npz").exists() and rm.joint_names() == []
    P, _, _ = rm.surface(None)
    assert P[:, 2].max() < 0.6  # no arm


def test_a_real_robot_free_frame_the_detector_fires_on_does_not_verify(fitter) -> None:
    """Real depth (TUM fr1_plant, tests/data/README.md): version 1's most confident false
    detection there (0.999) fails verification, at every detection it gives. The test pins
    version 1 (kept in model/weights/), the detector known to be fooled there; how often the
    shipped one fires on held-out real frames such as this one (frame 33, held out from
    training) is measured in docs/model-card.md, not asserted here."""
    from robocal.geometry.sensors import Sensor
    from robocal.geometry.transforms import transform_points
    from robocal.geometry.upright import T_world_upright

    z = np.load(Path(__file__).parent / "data" / "tum_fr1_plant_one_frame.npz")
    K = z["K"]
    sensor = Sensor.from_intrinsics(640, 480, K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                                    depth_kind="planar")
    T_wc = z["cam2world"].astype(np.float64)
    T_wu = T_world_upright(T_wc, z["world_up"])
    pts = transform_points(inv_T(T_wu) @ T_wc, sensor.points(z["depth_mm"])).astype(np.float32)
    dets = Detector.load(DEFAULT_WEIGHTS.with_name("husky_iiwa-v1.pt")).detect(pts)
    assert dets and dets[0].score > 0.9  # the detector alone is fooled
    for d in dets:
        assert not fitter.fit(pts, d.T_upright_base).verified


def test_pooled_evaluations_equal_evaluating_the_datasets_together(arm_moving: Dataset,
                                                                   decoys: Dataset) -> None:
    """A held-out set spans datasets (lenses, sensors): pooling per-dataset evaluations gives
    what one evaluation over all of them gives, one AP ranking over every frame."""
    from robocal.model.evaluate import evaluate_fit, pool_fit

    both = evaluate_fit([arm_moving.root, decoys.root])
    parts = [evaluate_fit(arm_moving.root), evaluate_fit(decoys.root)]
    pooled = pool_fit(parts, load_profile().box_center_base)
    for a, b in ((both.detector, pooled.detector), (both.verified, pooled.verified)):
        assert a.frames == b.frames == len(arm_moving) + len(decoys)
        assert a.ap50 == pytest.approx(b.ap50) and a.fp_empty_frames == b.fp_empty_frames
        assert a.pos_err_median_m == pytest.approx(b.pos_err_median_m)
    assert both.fp_verified_frames == pooled.fp_verified_frames
    assert pooled.detector.empty_frames == parts[1].detector.empty_frames


def test_the_server_verifies_with_its_occluder_setting() -> None:
    """``ROBOCAL_VERIFY_OCCLUDERS_HIDE`` reaches the fitter the worker verifies with."""
    from robocal.server.metrics import Metrics
    from robocal.server.service import Service
    from robocal.server.settings import Settings

    for hide in (False, True):
        svc = Service(Settings(device="cpu", verify_occluders_hide=hide,
                               keep_freed_memory=False), Metrics())
        svc._load_model()
        assert svc.fitter.cfg.occluders_hide is hide


def test_eval_model_heading_turns_round_only_the_boxes_the_fit_turned(
        arm_moving: Dataset, profile) -> None:
    """benchmarks/eval_model_heading.py on clean frames: a detection at the truth keeps its
    box; one turned round (180 degrees about the base) comes back by exactly pi, its box
    otherwise untouched; nothing else of the fit reaches the boxes."""
    import importlib.util

    from robocal.geometry.boxes import box_from_T
    from robocal.model.detector import Detection
    from robocal.model.evaluate import FrameResult

    spec = importlib.util.spec_from_file_location(
        "eval_model_heading", Path(__file__).parents[1] / "benchmarks" / "eval_model_heading.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    fitter = PoseFitter.for_profile(profile, FitConfig(starts=2))
    for fid in arm_moving.ids[:3]:
        pts, T_true, _ = truth_upright(arm_moving, fid)
        T_back = T_true @ make_T(rot_z(np.pi), [0.0, 0.0, 0.0])
        dets = [Detection(score=s, box=box_from_T(T, profile.box_center_base, profile.box_size),
                          T_upright_base=T) for s, T in ((0.9, T_true), (0.8, T_back))]
        res = FrameResult(boxes=np.stack([d.box for d in dets]), scores=np.array([0.9, 0.8]),
                          gt=dets[0].box[None], gt_hard=np.zeros(1, bool))
        got, ms, turned = bench.with_model_heading(fitter, pts, dets, res, top=8, min_score=0.5)
        assert turned == 1 and len(ms) == 2, fid
        np.testing.assert_array_equal(got.boxes[0], res.boxes[0])
        np.testing.assert_array_equal(got.boxes[1, :6], res.boxes[1, :6])
        assert abs(wrap_angle(got.boxes[1, 6] - res.boxes[1, 6] - np.pi)) < 1e-12
        assert abs(wrap_angle(got.boxes[1, 6] - res.boxes[0, 6])) < 1e-9
        # Below min_score: not fitted, not touched.
        got, ms, turned = bench.with_model_heading(fitter, pts, dets, res, top=8, min_score=0.85)
        assert (turned, len(ms)) == (0, 1)
        np.testing.assert_array_equal(got.boxes, res.boxes)
