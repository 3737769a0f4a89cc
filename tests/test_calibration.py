"""server/calibration.py against ground truth: per-frame round trip, robust 4-DoF fusion."""

from __future__ import annotations

import numpy as np
import pytest

from robocal.geometry.transforms import inv_T, make_T, rot_z, rotation_angle_deg, rpy_to_R
from robocal.server.calibration import (
    SIGMA_POS_M,
    SIGMA_YAW_RAD,
    R_level,
    SessionCalibration,
    frame_T_map_world,
    fuse,
)

CENTER_BASE = np.array([0.155, 0.0, 0.62])  # husky_iiwa's box centre in the base frame


def random_up(rng: np.random.Generator) -> np.ndarray:
    """A world up that is not [0, 1, 0]: a tilted, arbitrary direction."""
    up = rng.normal(size=3)
    return up / np.linalg.norm(up)


def true_T_map_world(rng: np.random.Generator, up: np.ndarray) -> np.ndarray:
    R = rot_z(rng.uniform(-np.pi, np.pi)) @ R_level(up)
    return make_T(R, rng.uniform(-20, 20, 3))


def robot_track(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """True T_map_base of a robot driving an arc on the map's floor."""
    yaw0, xy0 = rng.uniform(-np.pi, np.pi), rng.uniform(-2, 2, 2)
    v, w = rng.uniform(0, 0.5), rng.uniform(-0.3, 0.3)
    out = []
    for k in range(n):
        t = 0.2 * k
        yaw = yaw0 + w * t
        xy = xy0 + v * t * np.array([np.cos(yaw0 + w * t / 2), np.sin(yaw0 + w * t / 2)])
        out.append(make_T(rot_z(yaw), [*xy, 0.0]))
    return out


def about_up(up: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about the world's up axis."""
    Rl = R_level(up)
    return Rl.T @ rot_z(angle) @ Rl


def flip(T_world_base: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The detector's 180-degree heading error: the same box, front taken for back."""
    T_flip = make_T(rot_z(np.pi), CENTER_BASE - rot_z(np.pi) @ CENTER_BASE)
    return T_world_base @ T_flip


def noisy_detection(T_world_base: np.ndarray, up: np.ndarray, rng: np.random.Generator,
                    sigma_m: float, sigma_deg: float) -> np.ndarray:
    """The detector's noise: yaw about up and a position error (detections stay upright)."""
    R = about_up(up, np.radians(rng.normal(0, sigma_deg))) @ T_world_base[:3, :3]
    return make_T(R, T_world_base[:3, 3] + rng.normal(0, sigma_m, 3))


def wrong_detection(T_world_base: np.ndarray, up: np.ndarray, rng: np.random.Generator
                    ) -> np.ndarray:
    """Clutter or another robot: somewhere else, any heading."""
    R = about_up(up, rng.uniform(-np.pi, np.pi)) @ T_world_base[:3, :3]
    offset = rng.normal(size=3)
    offset -= np.dot(offset, up) * up
    offset *= rng.uniform(0.8, 3.0) / np.linalg.norm(offset)
    return make_T(R, T_world_base[:3, 3] + offset)


def errors(T_est: np.ndarray, T_true: np.ndarray, T_map_bases: list[np.ndarray]
           ) -> tuple[float, float]:
    """(rotation error deg, worst translation error m at the robot's positions).

    The error of T_map_world's own translation is the error at the world's origin, which can
    be tens of metres from the robot; what the user sees is the error where the robot is.
    """
    ang = rotation_angle_deg(T_est[:3, :3].T @ T_true[:3, :3])
    T_wm = inv_T(T_true)
    worst = 0.0
    for T_mb in T_map_bases:
        p_w = T_wm[:3, :3] @ T_mb[:3, 3] + T_wm[:3, 3]
        worst = max(worst, float(np.linalg.norm(T_est[:3, :3] @ p_w + T_est[:3, 3]
                                                - T_mb[:3, 3])))
    return ang, worst


def make_session(seed: int, n: int, outlier_frac: float, sigma_m: float = 0.03,
                 sigma_deg: float = 1.0, loc_sigma_m: float = 0.02):
    rng = np.random.default_rng(seed)
    up = random_up(rng)
    T_mw = true_T_map_world(rng, up)
    truth = robot_track(rng, n)
    T_wm = inv_T(T_mw)
    n_out = int(round(outlier_frac * n))
    bad = set(rng.choice(n, n_out, replace=False).tolist())
    T_mb_reported, T_wb_detected, kinds = [], [], []
    for k, T_mb in enumerate(truth):
        T_wb = noisy_detection(T_wm @ T_mb, up, rng, sigma_m, sigma_deg)
        kind = "good"
        if k in bad:
            kind = "flip" if k % 2 == 0 else "wrong"
            T_wb = flip(T_wb, up) if kind == "flip" else wrong_detection(T_wb, up, rng)
        loc = make_T(rot_z(np.radians(rng.normal(0, 0.5))),
                     [*rng.normal(0, loc_sigma_m, 2), 0.0])
        T_mb_reported.append(T_mb @ loc)
        T_wb_detected.append(T_wb)
        kinds.append(kind)
    return up, T_mw, truth, T_mb_reported, T_wb_detected, kinds


# -----------------------------------------------------------------------------------------


def test_R_level_maps_up_to_z() -> None:
    rng = np.random.default_rng(0)
    for up in [random_up(rng) for _ in range(20)] + [np.array([0, 0, 1.0]),
                                                      np.array([0, 0, -1.0]),
                                                      np.array([0, 1.0, 0])]:
        R = R_level(up)
        np.testing.assert_allclose(R @ up, [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_frame_round_trip() -> None:
    """T_map_world = T_map_base @ inv(T_world_base) recovers the truth, any frames."""
    rng = np.random.default_rng(1)
    for _ in range(10):
        T_mw = make_T(rpy_to_R(*rng.uniform(-np.pi, np.pi, 3)), rng.uniform(-20, 20, 3))
        T_mb = make_T(rpy_to_R(*rng.uniform(-np.pi, np.pi, 3)), rng.uniform(-5, 5, 3))
        T_wb = inv_T(T_mw) @ T_mb
        np.testing.assert_allclose(frame_T_map_world(T_mb, T_wb), T_mw, atol=1e-9)
        np.testing.assert_allclose(frame_T_map_world(T_mb, T_wb) @ T_wb, T_mb, atol=1e-9)


def test_noise_free_fusion_is_exact() -> None:
    up, T_mw, truth, _, _, _ = make_session(2, 10, 0.0)
    T_wb = [inv_T(T_mw) @ T for T in truth]
    est = fuse(truth, T_wb, up)
    np.testing.assert_allclose(est.T_map_world, T_mw, atol=1e-9)
    assert est.frames == est.inliers == 10
    # The uncertainty is the priors' over the frames, not the (zero) spread of exact data.
    assert est.sigma_t_m > 0 and 0 < est.sigma_yaw_deg < np.degrees(SIGMA_YAW_RAD)


def test_uncertainty_shrinks_with_frames_and_weighs_them() -> None:
    up, T_mw, truth, T_mb, T_wb, _ = make_session(3, 40, 0.0, sigma_m=0.02, sigma_deg=0.5)
    few = fuse(T_mb[:10], T_wb[:10], up, sigma_pos_m=[0.02] * 10,
               sigma_yaw_rad=[np.radians(0.5)] * 10)
    many = fuse(T_mb, T_wb, up, sigma_pos_m=[0.02] * 40, sigma_yaw_rad=[np.radians(0.5)] * 40)
    assert many.sigma_t_m < few.sigma_t_m and many.sigma_yaw_deg < few.sigma_yaw_deg
    # sqrt(N) shrinkage of the yaw: 4x the frames, about half the sigma.
    assert 0.4 < many.sigma_yaw_deg / few.sigma_yaw_deg < 0.6
    # A frame far off but declared uncertain barely moves the estimate; declared certain, it
    # pulls it (both inside the consensus tolerances).
    off = make_T(T_wb[0][:3, :3], T_wb[0][:3, 3] + [0.15, 0.0, 0.0])
    sig = [0.02] * 10
    loose = fuse(T_mb[:10], [off, *T_wb[1:10]], up, sigma_pos_m=[2.0, *sig[1:]],
                 sigma_yaw_rad=[np.radians(0.5)] * 10)
    tight = fuse(T_mb[:10], [off, *T_wb[1:10]], up, sigma_pos_m=[0.002, *sig[1:]],
                 sigma_yaw_rad=[np.radians(0.5)] * 10)
    _, d_loose = errors(loose.T_map_world, few.T_map_world, T_mb[:1])
    _, d_tight = errors(tight.T_map_world, few.T_map_world, T_mb[:1])
    assert d_loose < 0.005 < d_tight


def test_status_searching_converging_locked() -> None:
    up, T_mw, truth, T_mb, T_wb, _ = make_session(4, 30, 0.0, sigma_m=0.005, sigma_deg=0.1,
                                                  loc_sigma_m=0.005)
    cal = SessionCalibration(up, search_min=3, lock_min=10, lock_sigma_t_m=0.01,
                             lock_sigma_yaw_deg=0.3)
    seen = []
    for k in range(30):
        cal.add(T_mb[k], T_wb[k], 0.01, np.radians(0.2))
        seen.append(cal.status)
    assert seen[:2] == ["searching"] * 2 and seen[2] == "converging" and seen[-1] == "locked"
    assert seen.index("locked") >= 9  # never locked on fewer than lock_min frames
    cal.reset()
    assert cal.status == "searching" and cal.fused is None


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("outlier_frac", [0.0, 0.2, 0.3])
def test_fusion_rejects_flips_and_wrong_detections(seed: int, outlier_frac: float) -> None:
    n = 30
    up, T_mw, truth, T_mb, T_wb, kinds = make_session(seed, n, outlier_frac)
    est = fuse(T_mb, T_wb, up)
    ang, dt = errors(est.T_map_world, T_mw, truth)
    assert ang < 1.0 and dt < 0.05, (ang, dt)
    # world_up lands on the map's +z exactly: the fused estimate has 4 degrees of freedom.
    np.testing.assert_allclose(est.T_map_world[:3, :3] @ up, [0, 0, 1], atol=1e-9)
    good = np.array([k == "good" for k in kinds])
    assert est.frames == n
    assert not est.inlier_mask[~good].any(), "an outlier was taken as an inlier"
    assert est.inliers >= good.sum() - 2  # a 3-sigma good frame may be left out
    assert 0.2 < est.sigma_yaw_deg < 3.0  # the good frames' 1-degree heading noise
    assert est.sigma_t_m > 0


def test_a_plain_mean_would_be_dragged() -> None:
    """The reason for the consensus: flips move a naive average by metres and degrees."""
    up, T_mw, truth, T_mb, T_wb, _ = make_session(3, 30, 0.3)
    per_frame = np.stack([frame_T_map_world(a, b) for a, b in zip(T_mb, T_wb, strict=True)])
    U, _, Vt = np.linalg.svd(per_frame[:, :3, :3].mean(axis=0))
    T_mean = make_T(U @ Vt, per_frame[:, :3, 3].mean(axis=0))
    ang_mean, dt_mean = errors(T_mean, T_mw, truth)
    ang, dt = errors(fuse(T_mb, T_wb, up).T_map_world, T_mw, truth)
    assert ang_mean > 5 * ang and dt_mean > 5 * dt


def test_flipped_frames_only_minority_and_static_robot() -> None:
    """A robot standing still: the yaw comes from headings alone, still not dragged."""
    rng = np.random.default_rng(4)
    up = random_up(rng)
    T_mw = true_T_map_world(rng, up)
    T_mb_true = make_T(rot_z(0.7), [1.0, -2.0, 0.0])
    T_wb = []
    for k in range(20):
        T = noisy_detection(inv_T(T_mw) @ T_mb_true, up, rng, 0.02, 1.0)
        T_wb.append(flip(T, up) if k % 4 == 0 else T)  # 25% flips
    est = fuse([T_mb_true] * 20, T_wb, up)
    ang, dt = errors(est.T_map_world, T_mw, [T_mb_true])
    assert ang < 1.0 and dt < 0.03
    assert est.inliers == 15


def test_single_frame_and_disagreeing_pair() -> None:
    up, T_mw, truth, T_mb, T_wb, _ = make_session(5, 2, 0.0)
    one = fuse(T_mb[:1], T_wb[:1], up)
    assert one.frames == one.inliers == 1
    # One frame: the prior's own uncertainty (3 axes of SIGMA_POS_M).
    assert one.sigma_t_m == pytest.approx(np.sqrt(3) * SIGMA_POS_M)
    # The 4-DoF projection of the frame's own estimate.
    T1 = frame_T_map_world(T_mb[0], T_wb[0])
    assert rotation_angle_deg(one.T_map_world[:3, :3].T @ T1[:3, :3]) < 0.5
    # Two frames, one flipped: one of them wins, never their average.
    est = fuse([T_mb[0], T_mb[1]], [T_wb[0], flip(T_wb[1], up)], up)
    assert est.inliers == 1
    assert fuse([], [], up) is None


def test_session_calibration_window_and_reset() -> None:
    up, T_mw, truth, T_mb, T_wb, _ = make_session(6, 30, 0.2)
    cal = SessionCalibration(up, window=10)
    assert cal.fused is None
    for a, b in zip(T_mb, T_wb, strict=True):
        T_frame = cal.add(a, b)
        np.testing.assert_allclose(T_frame, frame_T_map_world(a, b))
    assert len(cal) == 10 and cal.fused.frames == 10
    ang, dt = errors(cal.fused.T_map_world, T_mw, truth[-10:])
    assert ang < 1.5 and dt < 0.06
    cal.reset()
    assert len(cal) == 0 and cal.fused is None
