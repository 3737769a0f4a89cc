"""Headset-to-map calibration: per frame, and fused robustly over a session's frames.

Per frame (ROBOT.md): ``T_map_world = T_map_base @ inv(T_world_base)``, with T_world_base
from the detector and T_map_base from the robot's localisation at the frame's time.

Fused: the headset tracks gravity and the map is z-up, so the rotation of T_map_world is
fixed up to a yaw: ``R_map_world = Rz(theta) @ R_level``, where R_level is a fixed rotation
taking ``world_up`` to +z. Four unknowns remain (theta and a translation). Each frame i gives
the robot's base position and heading twice: in the levelled world (``q_i``, ``psi_w_i``, from
the detection) and in the map (``m_i``, ``psi_m_i``, from localisation). The model is

    m_i = Rz(theta) q_i + t        psi_m_i = psi_w_i + theta

A wrong detection (clutter, another robot) or a flipped heading (the front taken for the back)
breaks both equations at once, so frames are screened by consensus before any averaging:

1. Hypotheses: for a frame j, the frames whose heading offset ``theta_i = psi_m_i - psi_w_i``
   lies within ``yaw_tol`` of theta_j; their circular mean yaw and the median translation.
2. Inliers of a hypothesis: those frames whose robot position, mapped through it, lands
   within ``pos_tol`` of where localisation put it. Position residuals are taken at the robot,
   not at the world origin: there a small yaw error would be multiplied by however far away
   the headset's world origin happens to be.
3. The hypothesis with the most inliers is refined by least squares over its inliers (robot
   positions and headings together), then inliers are re-selected and it is refined again.

Pure numpy and no I/O: unit-tested against ground truth in tests/test_calibration.py.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from robocal.geometry.transforms import axis_angle_to_R, inv_T, make_T, rot_z, wrap_angle

# Prior noise of the two kinds of observation, which only weigh them against each other in
# the refinement: a detection's robot position (m) and its heading (rad).
SIGMA_POS_M = 0.05
SIGMA_YAW_RAD = np.radians(3.0)
MAX_HYPOTHESES = 64  # hypotheses tried per estimate: the cost is O(MAX_HYPOTHESES * frames)


def frame_T_map_world(T_map_base: np.ndarray, T_world_base: np.ndarray) -> np.ndarray:
    """One frame's calibration, (4,4): T_map_base @ inv(T_world_base)."""
    return T_map_base @ inv_T(T_world_base)


def R_level(world_up: Sequence[float]) -> np.ndarray:
    """A fixed rotation taking unit ``world_up`` to +z (the shortest one; any would do)."""
    up = np.asarray(world_up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(up, z)
    s, c = np.linalg.norm(v), float(np.dot(up, z))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])  # up = -z: half turn about x
    return axis_angle_to_R(v, np.arctan2(s, c))


@dataclass(frozen=True)
class FusedEstimate:
    T_map_world: np.ndarray  # (4,4); R @ world_up = +z exactly
    frames: int
    inliers: int
    sigma_t_m: float  # one sigma, at the robot's latest position, from the fit's information
    sigma_yaw_deg: float  # one sigma of the yaw
    inlier_mask: np.ndarray  # (frames,) bool, oldest first


def _circular_mean(a: np.ndarray) -> float:
    return float(np.arctan2(np.sin(a).sum(), np.cos(a).sum()))


def _refine(theta0: float, q: np.ndarray, m: np.ndarray, theta_i: np.ndarray,
            wp: np.ndarray | None = None, wy: np.ndarray | None = None
            ) -> tuple[float, np.ndarray, float]:
    """Weighted least squares over (theta, t) on the given frames; Newton in theta, t
    eliminated. Returns theta, t and the curvature of the cost in theta (its information).

    cost = sum wp_i |m_i - Rz q_i - t|^2 + sum wy_i wrap(theta_i - theta)^2, the weights the
    inverse variances of each frame's position and heading. For fixed theta the best t is
    mean_w(m) - Rz mean_w(q); what is left of the position term is
    -2 (C cos theta + S sin theta) plus a constant (a weighted 2D Procrustes in x, y).
    """
    n = len(theta_i)
    wp = np.full(n, 1.0 / SIGMA_POS_M**2) if wp is None else wp
    wy = np.full(n, 1.0 / SIGMA_YAW_RAD**2) if wy is None else wy
    mq = (q * wp[:, None]).sum(axis=0) / wp.sum()
    mm = (m * wp[:, None]).sum(axis=0) / wp.sum()
    a = m[:, :2] - mm[:2]
    b = q[:, :2] - mq[:2]
    C = float(np.sum(wp * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))
    S = float(np.sum(wp * (a[:, 1] * b[:, 0] - a[:, 0] * b[:, 1])))
    theta = theta0
    hess = 2 * float(wy.sum())
    for _ in range(20):
        d = wrap_angle(theta_i - theta)
        grad = 2 * (C * np.sin(theta) - S * np.cos(theta)) - 2 * float(np.sum(wy * d))
        hess = 2 * (C * np.cos(theta) + S * np.sin(theta)) + 2 * float(wy.sum())
        if hess <= 0:  # far from the minimum (cannot happen from a consensus start): stop
            break
        step = grad / hess
        theta = float(wrap_angle(theta - step))
        if abs(step) < 1e-10:
            break
    t = mm - rot_z(theta) @ mq
    return theta, t, max(hess / 2, 1e-12)


def fuse(T_map_base: Sequence[np.ndarray], T_world_base: Sequence[np.ndarray],
         world_up: Sequence[float], yaw_tol_deg: float = 10.0, pos_tol_m: float = 0.3,
         sigma_pos_m: Sequence[float] | None = None, sigma_yaw_rad: Sequence[float] | None = None
         ) -> FusedEstimate | None:
    """Fuse per-frame observations (oldest first) into one 4-DoF T_map_world; None if empty.

    ``sigma_pos_m`` / ``sigma_yaw_rad``: each frame's one-sigma uncertainty of the robot's
    position (per axis) and heading, detection and localisation together; frames are weighed
    by their inverses. Without them every frame gets the fixed prior (SIGMA_POS_M, SIGMA_YAW_RAD).
    """
    n = len(T_map_base)
    if n == 0:
        return None
    if len(T_world_base) != n:
        raise ValueError("T_map_base and T_world_base differ in length")
    Rl = R_level(world_up)
    T_mb = np.asarray(T_map_base, dtype=np.float64).reshape(n, 4, 4)
    T_wb = np.asarray(T_world_base, dtype=np.float64).reshape(n, 4, 4)
    q = T_wb[:, :3, 3] @ Rl.T  # robot base positions in the levelled world
    m = T_mb[:, :3, 3]  # and in the map
    R_lb = Rl @ T_wb[:, :3, :3]
    psi_w = np.arctan2(R_lb[:, 1, 0], R_lb[:, 0, 0])
    psi_m = np.arctan2(T_mb[:, 1, 0], T_mb[:, 0, 0])
    theta_i = wrap_angle(psi_m - psi_w)
    yaw_tol, pos_tol = np.radians(yaw_tol_deg), pos_tol_m
    sp = np.full(n, SIGMA_POS_M) if sigma_pos_m is None else np.asarray(sigma_pos_m, float)
    sy = np.full(n, SIGMA_YAW_RAD) if sigma_yaw_rad is None else np.asarray(sigma_yaw_rad, float)
    wp_all, wy_all = 1.0 / sp**2, 1.0 / sy**2

    def inliers_of(theta: float, t: np.ndarray, among: np.ndarray) -> np.ndarray:
        pos_res = np.linalg.norm(m - (q @ rot_z(theta).T + t), axis=1)
        return among & (pos_res < pos_tol) & (np.abs(wrap_angle(theta_i - theta)) < yaw_tol)

    # 1-2: consensus. Hypotheses from evenly spread frames, newest included.
    cands = np.unique(np.linspace(n - 1, 0, min(n, MAX_HYPOTHESES)).round().astype(int))
    best: tuple[int, float, np.ndarray] | None = None  # (count, -residual, mask)
    all_frames = np.ones(n, dtype=bool)
    for j in cands:
        near = np.abs(wrap_angle(theta_i - theta_i[j])) < yaw_tol
        theta = _circular_mean(theta_i[near])
        t = np.median(m[near] - q[near] @ rot_z(theta).T, axis=0)
        mask = inliers_of(theta, t, near)
        if not mask.any():
            continue
        res = float(np.sum(np.abs(wrap_angle(theta_i[mask] - theta))))
        key = (int(mask.sum()), -res)
        if best is None or key > best[:2]:
            best = (key[0], key[1], mask)
    # A lone frame is always its own inlier; several that all disagree still give the best.
    mask = best[2] if best is not None else np.eye(n, dtype=bool)[n - 1]

    # 3: refine, re-select, refine.
    theta, t, info = _refine(_circular_mean(theta_i[mask]), q[mask], m[mask], theta_i[mask],
                             wp_all[mask], wy_all[mask])
    reselected = inliers_of(theta, t, all_frames)
    if reselected.sum() >= mask.sum():
        mask = reselected
        theta, t, info = _refine(theta, q[mask], m[mask], theta_i[mask], wp_all[mask],
                                 wy_all[mask])

    R_map_world = rot_z(theta) @ Rl
    T_map_world = make_T(R_map_world, t)
    # One-sigma uncertainty from the weighted fit's information, at the robot's latest
    # position (where the overlay is drawn), not at the world origin: the weighted mean
    # position's variance (3 axes) plus the yaw's, times the lever from the frames' centroid.
    var_yaw = 1.0 / info
    w = wp_all[mask]
    q_mean = (q[mask] * w[:, None]).sum(axis=0) / w.sum()
    lever = float(np.linalg.norm((q[-1] - q_mean)[:2]))
    sigma_t = float(np.sqrt(3.0 / w.sum() + lever**2 * var_yaw))
    sigma_yaw = float(np.degrees(np.sqrt(var_yaw)))
    return FusedEstimate(T_map_world=T_map_world, frames=n, inliers=int(mask.sum()),
                         sigma_t_m=sigma_t, sigma_yaw_deg=sigma_yaw, inlier_mask=mask)


class SessionCalibration:
    """A session's verified frames (a bounded window, newest kept), its fused estimate, and
    the fused status (PROTOCOL.md): ``searching`` until ``search_min`` frames agree,
    ``converging`` until ``lock_min`` do and the uncertainty at the robot is within the lock
    thresholds, then ``locked``."""

    def __init__(self, world_up: Sequence[float], window: int = 300, yaw_tol_deg: float = 10.0,
                 pos_tol_m: float = 0.3, search_min: int = 3, lock_min: int = 10,
                 lock_sigma_t_m: float = 0.01, lock_sigma_yaw_deg: float = 0.3,
                 loc_sigma_m: float = 0.0, loc_sigma_yaw_deg: float = 0.0) -> None:
        self.world_up = np.asarray(world_up, dtype=np.float64)
        self.yaw_tol_deg, self.pos_tol_m = yaw_tol_deg, pos_tol_m
        self.search_min, self.lock_min = search_min, lock_min
        self.lock_sigma_t_m, self.lock_sigma_yaw_deg = lock_sigma_t_m, lock_sigma_yaw_deg
        # The robot's localisation noise per frame, added to each detection's own uncertainty.
        self.loc_sigma_m, self.loc_sigma_yaw_rad = loc_sigma_m, np.radians(loc_sigma_yaw_deg)
        self._T_map_base: deque[np.ndarray] = deque(maxlen=window)
        self._T_world_base: deque[np.ndarray] = deque(maxlen=window)
        self._sigma: deque[tuple[float, float]] = deque(maxlen=window)
        self._fused: FusedEstimate | None = None

    def __len__(self) -> int:
        return len(self._T_map_base)

    def add(self, T_map_base: np.ndarray, T_world_base: np.ndarray,
            sigma_pos_m: float = SIGMA_POS_M, sigma_yaw_rad: float = SIGMA_YAW_RAD
            ) -> np.ndarray:
        """Add a verified frame's observation and its detection's uncertainty (the robot's
        localisation noise is added here); returns its T_map_world."""
        self._T_map_base.append(np.asarray(T_map_base, dtype=np.float64))
        self._T_world_base.append(np.asarray(T_world_base, dtype=np.float64))
        self._sigma.append((float(np.hypot(sigma_pos_m, self.loc_sigma_m)),
                            float(np.hypot(sigma_yaw_rad, self.loc_sigma_yaw_rad))))
        self._fused = None
        return frame_T_map_world(T_map_base, T_world_base)

    @property
    def fused(self) -> FusedEstimate | None:
        if self._fused is None and len(self):
            sp, sy = zip(*self._sigma, strict=True)
            self._fused = fuse(list(self._T_map_base), list(self._T_world_base), self.world_up,
                               self.yaw_tol_deg, self.pos_tol_m, sp, sy)
        return self._fused

    @property
    def status(self) -> str:
        est = self.fused
        if est is None or est.inliers < self.search_min:
            return "searching"
        if (est.inliers >= self.lock_min and est.sigma_t_m <= self.lock_sigma_t_m
                and est.sigma_yaw_deg <= self.lock_sigma_yaw_deg):
            return "locked"
        return "converging"

    def reset(self) -> None:
        self._T_map_base.clear()
        self._T_world_base.clear()
        self._sigma.clear()
        self._fused = None
