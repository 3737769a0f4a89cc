"""Refine a detection to the robot's surface, and verify that the robot is what was seen.

    fitter = PoseFitter.for_profile(profile)
    fit = fitter.fit(cloud_upright, det.T_upright_base, joints=None)
    fit.T_upright_base, fit.cov, fit.verified, fit.rmse_m, fit.inlier_frac, fit.coverage

Everything happens in the upright frame (z = up, the camera at the origin), with 4 degrees of
freedom (x, y, z, yaw): gravity is known from the headset, so roll and pitch are not guessed.

Refinement: robust (Geman-McClure) point-to-plane ICP of the model's *visible* surface
(z-buffered from the camera) to the observed points near the detection. The correspondences run
from the model to the cloud, so clutter, the floor and an arm whose pose is unknown (left out
of the model) pull on nothing. Several starts (the detector's yaw and its flip, then more where
the best is weak) recover a start outside the basin and a heading taken backwards; the best is
the one whose surface the depth explains best.

Verification asks whether the posed model explains the depth along the camera's own rays: for
each visible model point, the measured point on (nearly) the same ray is on the surface
(covered), in front of it (occluded: something nearer hides the robot), or behind it (seen
through: free space where the robot's surface would stand: strong evidence against it).
With ``coverage`` = covered / rays measured, ``inlier_frac`` = the share of observed points in
the robot's rigid box that lie on the model, the residual, and, without ``joints``, something
standing above the arm's mount, a detection is ``verified`` only if all hold.

The uncertainty of the pose is the inverse of the registration's information matrix, scaled by
the residual, inflated by ``cov_scale`` (neighbouring depth errors are correlated, so the raw
matrix is overconfident; the scale is measured, docs/model-card.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from robocal.geometry.transforms import make_T, rot_z, transform_points, wrap_angle, yaw_of
from robocal.model.profiles import RobotProfile
from robocal.model.robot_model import Joint, RobotModel, load_robot_model, voxel_first


@dataclass(frozen=True)
class FitConfig:
    model_voxel_m: float = 0.025  # model samples used by the fine registration, verification
    coarse_voxel_m: float = 0.05  # sparser samples for the starts: 1/4 of the work
    max_observed: int = 6000  # observed points near the detection kept for the registration
    crop_margin_m: float = 0.35  # how far around the detected box to take observed points
    zbuffer_rad: float = 0.006  # visibility bins (about 1.7 long-throw pixels)
    zbuffer_depth_m: float = 0.04  # a model point within this of the nearest one is visible
    coarse_iters: int = 20
    fine_iters: int = 8
    coarse_corr_m: tuple[float, float] = (0.40, 0.05)  # max correspondence, first to last
    fine_corr_m: tuple[float, float] = (0.05, 0.02)
    converged_m: float = 5e-4  # an increment below these ends the iterations
    converged_rad: float = 5e-4
    starts: int = 8  # yaw starts: the detector's, its flip, then 45-degree steps between
    ambiguous_ratio: float = 0.9  # a turned-round rival this close: the heading is a guess
    good_enough: float = 0.85  # share of the visible surface explained that ends the search
    # verification
    ray_rad: float = 0.006  # a measured point within this angle is on the model point's ray
    on_surface_m: float = 0.03  # |range difference| that counts as "on the surface"
    through_m: float = 0.10  # measured this much beyond the surface: seen through it
    # Measured on a tuning set (arm moving, the real lens, decoys): correct fits had
    # coverage >= 0.67 and inlier_frac >= 0.94 (5th percentiles), wrong ones <= 0.53 / 0.83.
    min_coverage: float = 0.60
    min_inlier_frac: float = 0.88
    max_rmse_m: float = 0.02
    max_seen_through: float = 0.10  # correct fits: p95 0.05 on the tuning set
    min_visible: int = 80  # model points the camera can see: fewer, nothing to verify on
    min_arm_points: int = 15  # shoulder rays that must be measured (the arm's mount in view)
    max_arm_through: float = 0.5  # share of them seen through: no arm stands there
    # A return this much nearer than the model, outside the robot's box grown by
    # ``occluder_margin_m``, is something standing in front of the robot: it hides the ray
    # (no evidence either way) instead of counting against coverage. False: every nearer
    # return counts against (the rule before 2026-12-18).
    occluders_hide: bool = True
    occluder_margin_m: float = 0.05
    cov_scale: float = 25.0  # inflation of the information-matrix covariance (measured)


@dataclass
class PoseFit:
    """A refined base pose, its uncertainty, and how well the robot's model explains the depth."""

    T_upright_base: np.ndarray  # (4,4)
    cov: np.ndarray  # (4,4) over (x, y, z, yaw): metres, radians
    rmse_m: float
    inlier_frac: float
    coverage: float
    seen_through: float
    visible: int  # model points visible from the camera
    arm_points: int | None  # observed points where the arm must stand (None: joints known)
    verified: bool
    starts: int = 0
    hidden: int = 0  # visible model rays hidden by something in front, outside the robot's box
    flipped: bool = False  # the winning start was the detector's heading turned round
    reasons: list[str] = field(default_factory=list)  # why verification failed

    @property
    def sigma_pos_m(self) -> float:
        """One-sigma horizontal position uncertainty, per axis."""
        return float(np.sqrt(max((self.cov[0, 0] + self.cov[1, 1]) / 2, 0.0)))

    @property
    def sigma_yaw_rad(self) -> float:
        return float(np.sqrt(max(self.cov[3, 3], 0.0)))

    @property
    def fit_dict(self) -> dict[str, float]:
        return {"rmse_m": self.rmse_m, "inlier_frac": self.inlier_frac,
                "coverage": self.coverage}


def _pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    return make_T(rot_z(yaw), (x, y, z))


class _Nearest:
    """Nearest observed point for each query, within a distance: small_gicp's KD-tree, which
    measured twice as fast as scipy's cKDTree for these sizes (docs/benchmarks.md)."""

    def __init__(self, points: np.ndarray) -> None:
        import small_gicp

        self._tree = small_gicp.KdTree(points, num_threads=1)

    def query(self, q: np.ndarray, d_max: float) -> tuple[np.ndarray, np.ndarray]:
        """-> (indices (M,) int, found (M,) bool: within d_max)."""
        idx, sq = self._tree.batch_nearest_neighbor_search(q, num_threads=1)
        idx = np.asarray(idx, dtype=np.int64)
        return idx, np.asarray(sq) < d_max * d_max


class _RangeImage:
    """The cloud as the sensor saw it about one direction: each ray cell keeps its nearest
    return, as the sensor's pixel would. Cells are ``cell_rad`` wide on the gnomonic plane
    about the basis ``B``'s third axis (about that angle near the axis), over the window
    ``lo``..``hi`` there."""

    # The window's half-width on the gnomonic plane at most: tan 76 deg. Rays further from
    # the axis have no cell (no measurement), and the grid stays under 1,400 cells a side.
    MAX_TAN = 4.0

    def __init__(self, cloud: np.ndarray, B: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 cell_rad: float) -> None:
        self.B, self.lo, self.cell = B, lo, cell_rad
        self._near: np.ndarray | None = None  # _near_mask's, made on first use
        self.shape = np.ceil((hi - lo) / cell_rad).astype(np.int64) + 1
        self.range = np.full(int(self.shape[0] * self.shape[1]), np.inf)
        # Column by column: boolean masks over (N, 2) arrays cost several times more here
        # (a Kinect frame is 300k points, and every fit builds one of these).
        gc = cloud @ B
        z = gc[:, 2]
        front = z > 1e-6
        z = np.where(front, z, 1.0)
        u, v = gc[:, 0] / z, gc[:, 1] / z
        win = front & (u >= lo[0]) & (u <= hi[0]) & (v >= lo[1]) & (v <= hi[1])
        cu = ((u[win] - lo[0]) / cell_rad).astype(np.int64)  # >= 0: floor is truncation
        cv = ((v[win] - lo[1]) / cell_rad).astype(np.int64)
        pw = cloud[win]
        np.minimum.at(self.range, cu * self.shape[1] + cv, np.sqrt(np.einsum("ij,ij->i", pw, pw)))

    @staticmethod
    def basis(axis: np.ndarray) -> np.ndarray:
        """(3,3): upright -> (e1, e2, axis) coordinates, e1 horizontal."""
        axis = axis / np.linalg.norm(axis)
        e1 = np.cross(axis, [0.0, 0.0, 1.0])
        if np.linalg.norm(e1) < 1e-9:  # looking straight up or down
            e1 = np.cross(axis, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        return np.stack([e1, np.cross(axis, e1), axis], axis=1)

    @classmethod
    def about(cls, cloud: np.ndarray, q: np.ndarray, cell_rad: float,
              pad_rad: float) -> _RangeImage:
        """A window round the directions of points q (M,3), ``pad_rad`` wider on each side
        (within MAX_TAN of their mean direction)."""
        d = q / np.linalg.norm(q, axis=1, keepdims=True)
        axis = d.mean(axis=0)
        B = cls.basis(axis if np.linalg.norm(axis) > 1e-6 else d[0])  # all round: any one
        g = d @ B
        g = g[g[:, 2] > 1e-6]
        uv = g[:, :2] / g[:, 2:3] if len(g) else np.zeros((1, 2))
        lo = np.maximum(uv.min(axis=0) - pad_rad, -cls.MAX_TAN)
        hi = np.minimum(uv.max(axis=0) + pad_rad, cls.MAX_TAN)
        return cls(cloud, B, lo, np.maximum(hi, lo), cell_rad)

    def lookup(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points q (M,3, upright) -> measured minus model range along each one's ray (M,),
        and whether that ray has a measurement (M,) bool (outside the window: none)."""
        diff, hit, _ = self.look(q, near=False)
        return diff, hit

    def look(self, q: np.ndarray, near: bool = True
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``lookup``'s two, and (near) (M,) bool: the cell of q's ray or one of its 8
        neighbours has a return; one projection of q for all three."""
        rq = np.linalg.norm(q, axis=1)
        gq = (q / np.maximum(rq, 1e-12)[:, None]) @ self.B
        ok = gq[:, 2] > 1e-6
        uv = gq[:, :2] / np.where(ok, gq[:, 2], 1.0)[:, None]
        c = np.floor((uv - self.lo) / self.cell).astype(np.int64)
        ok &= (c >= 0).all(axis=1) & (c < self.shape).all(axis=1)
        seen = np.full(len(q), np.inf)
        seen[ok] = self.range[c[ok, 0] * self.shape[1] + c[ok, 1]]
        hit = np.isfinite(seen)
        by = None
        if near:
            by = np.zeros(len(q), dtype=bool)
            by[ok] = self._near_mask()[c[ok, 0], c[ok, 1]]
        return np.where(hit, seen - rq, 0.0), hit, by

    def _near_mask(self) -> np.ndarray:
        """(shape) bool: cells with a return in them or in one of their 8 neighbours."""
        if self._near is None:
            has = np.isfinite(self.range).reshape(self.shape)
            pad = np.pad(has, 1)
            h, w = has.shape
            self._near = np.zeros_like(has)
            for dy in (0, 1, 2):
                for dx in (0, 1, 2):
                    self._near |= pad[dy:dy + h, dx:dx + w]
        return self._near


# A fit's view of the camera's rays: the range image, and the (lo, hi) box the robot fills.
_Sight = tuple[_RangeImage, np.ndarray, np.ndarray]


class PoseFitter:
    """The robot's model and the fit settings; ``fit`` is thread-safe (no state per call)."""

    def __init__(self, model: RobotModel, cfg: FitConfig | None = None,
                 box_min: tuple[float, float, float] | None = None,
                 box_max: tuple[float, float, float] | None = None) -> None:
        self.model = model
        self.cfg = cfg or FitConfig()
        P, N, _ = model.surface(None)  # rigid links: present in every pose of the arm
        keep = voxel_first(P, self.cfg.model_voxel_m)
        self._rigid = (P[keep].astype(np.float64), N[keep].astype(np.float64))
        keep = voxel_first(P, self.cfg.coarse_voxel_m)
        self._rigid_coarse = (P[keep].astype(np.float64), N[keep].astype(np.float64))
        # The rigid part's box (the Husky), for inlier_frac: the arm's reach is left out when
        # its pose is unknown, since arm points there would count against a correct fit.
        self.rigid_min = P.min(axis=0) - 0.03
        self.rigid_max = P.max(axis=0) + 0.03
        Pa, _, _ = model.surface(None, include_moving=True)
        self.box_min = np.asarray(box_min if box_min is not None else Pa.min(axis=0))
        self.box_max = np.asarray(box_max if box_max is not None else Pa.max(axis=0))
        # Where the arm must stand whatever its joints: the links right above its mount (the
        # shoulder, which turns about the vertical only), as a vertical cylinder.
        poses, moving = model.link_poses(None)
        first = next((j for j in model.joints if moving[j.child] and not moving[j.parent]),
                     None)  # the arm's first movable joint
        self.arm_region = self._arm_region(poses, first)
        self._shoulder = self._shoulder_points(poses, first)
        # Which of surface(joints)'s samples belong to links the joints move (the arm): the
        # same for every joints, so once here.
        self._arm_mask = np.concatenate([np.full(len(p), m) for p, m in
                                         zip(model.link_points, moving, strict=True) if len(p)])

    @classmethod
    def for_profile(cls, profile: RobotProfile, cfg: FitConfig | None = None) -> PoseFitter:
        """The fitter of a profile's robot: its (cached) model, and its label box as the box
        the robot stands in (what the server and every evaluation use)."""
        return cls(load_robot_model(profile), cfg, box_min=profile.box_min,
                   box_max=profile.box_max)

    # -- the model in a pose ---------------------------------------------------------------------
    def _model(self, joints: dict[str, float] | None
               ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """Fine (points, normals, arm (M,) bool) and coarse (points, normals) model samples
        in the base frame; ``arm`` marks the samples of links that move with the joints."""
        if joints is None:
            P, N = self._rigid
            return (P, N, np.zeros(len(P), dtype=bool)), self._rigid_coarse
        P, N, _ = self.model.surface(joints)
        arm = self._arm_mask
        fine = voxel_first(P, self.cfg.model_voxel_m)
        coarse = voxel_first(P, self.cfg.coarse_voxel_m)
        return ((P[fine].astype(np.float64), N[fine].astype(np.float64), arm[fine]),
                (P[coarse].astype(np.float64), N[coarse].astype(np.float64)))

    @staticmethod
    def _arm_region(poses: list[np.ndarray | None], j: Joint | None
                    ) -> tuple[np.ndarray, float, float, float] | None:
        """(xy centre, radius, z low, z high) in the base frame, or None without an arm."""
        if j is None:
            return None
        T_joint = poses[j.parent] @ j.T_parent_joint  # the first movable joint, in the base
        # The shoulder: from the first joint up to the second joint's height (link 1 of the
        # iiwa, 0.2 m), within 0.12 m of the axis.
        centre = T_joint[:2, 3]
        z0 = float(T_joint[2, 3])
        return centre, 0.12, z0 + 0.03, z0 + 0.30

    def _shoulder_points(self, poses: list[np.ndarray | None], j: Joint | None
                         ) -> np.ndarray | None:
        """(K,3) base-frame samples of the first moving link (at its default angle), or None."""
        if j is None or len(self.model.link_points[j.child]) == 0:
            return None
        P = transform_points(poses[j.child], self.model.link_points[j.child].astype(np.float64))
        return P[voxel_first(P, self.cfg.model_voxel_m)]

    # -- the fit -------------------------------------------------------------------------------
    def fit(self, cloud: np.ndarray, T_upright_base0: np.ndarray,
            joints: dict[str, float] | None = None) -> PoseFit:
        """Refine ``T_upright_base0`` on ``cloud`` ((N,3) upright, camera at the origin)."""
        cfg = self.cfg
        cloud = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
        # Non-finite points, and points at the camera (a points frame's invalid pixels sent
        # as zeros): no ray to judge along.
        cloud = cloud[np.isfinite(cloud).all(axis=1) & (np.einsum("ij,ij->i", cloud, cloud) > 0.01)]
        (P, N, arm_samples), (Pc, Nc) = self._model(joints)
        x0, y0, z0 = T_upright_base0[:3, 3]
        yaw0 = yaw_of(T_upright_base0[:3, :3])
        near = self._crop(cloud, T_upright_base0)
        if len(near) < 10 or len(P) == 0:
            return self._fail(T_upright_base0, "no points near the detection")
        tree = _Nearest(near)
        sight = self._sight(cloud, near, P, T_upright_base0, joints)
        # Starts: the detector's heading, its flip, and the headings between, 45 degrees
        # apart: a detector off by tens of degrees, or backwards, starts outside the basin.
        starts = [yaw0 + k * np.pi / 4 for k in (0, 4, 1, -1, 2, -2, 3, -3)][: cfg.starts]
        lo, hi = cfg.coarse_corr_m
        mid = hi + (lo - hi) * 0.6  # where the short first rounds of the other starts end
        results = [self._icp(tree, near, Pc, Nc, np.array([x0, y0, z0, yaw0]),
                             cfg.coarse_iters, (lo, hi), sight)]
        first = results[0]
        # The detector's heading explains the surface and something stands above the arm's
        # mount there (so it is not the Husky turned round): the turn-round need not be tried.
        # With joints the arm is in the model, and the ambiguity test below needs the rival.
        settled = joints is None and self.arm_region is not None and \
            first[1] / max(first[3], 1) >= cfg.good_enough and \
            self._arm_count(near, _pose(*first[0])) >= cfg.min_arm_points
        if not settled and len(starts) > 1:
            results.append(self._icp(tree, near, Pc, Nc, np.array([x0, y0, z0, starts[1]]),
                                     cfg.coarse_iters, (lo, hi), sight))
        # The detector's heading or its flip explains the surface: no need to look round.
        if not settled and max(r[1] / max(r[3], 1) for r in results) < cfg.good_enough \
                and len(starts) > 2:
            # Successive halving: every other heading a few iterations, the best two on.
            short = cfg.coarse_iters // 3
            others = [self._icp(tree, near, Pc, Nc, np.array([x0, y0, z0, y]), short, (lo, mid),
                                sight) for y in starts[2:]]
            for r in sorted(others, key=lambda r: r[1])[-2:]:
                results.append(self._icp(tree, near, Pc, Nc, r[0], cfg.coarse_iters - short,
                                         (mid, hi), sight))
        best = max(range(len(results)), key=lambda i: results[i][1])
        # The Husky alone is nearly symmetric front to back: where the two best headings
        # explain the surface about equally, the one with something above the arm's mount
        # wins (without joints the arm's pose is unknown, not its presence).
        if joints is None and self.arm_region is not None and len(results) > 1:
            a, b = sorted(range(len(results)), key=lambda i: results[i][1])[-2:][::-1]
            if results[b][1] > 0.85 * results[a][1]:
                arm = {i: self._arm_count(near, _pose(*results[i][0])) for i in (a, b)}
                if arm[b] > 2 * max(arm[a], 1):
                    best = b
        params = results[best][0]
        # With the whole robot modelled, a heading whose turn-round explains the surface as
        # well cannot be told (the arm out of view): a guess is not a verification.
        rivals = [r[1] for r in results
                  if abs(wrap_angle(r[0][3] - params[3])) > np.pi / 2]
        ambiguous = joints is not None and bool(rivals) and \
            max(rivals) >= cfg.ambiguous_ratio * results[best][1]
        params, _, H, _ = self._icp(tree, near, P, N, params, cfg.fine_iters, cfg.fine_corr_m,
                                    sight)
        T = _pose(*params)
        fit = self._verify(cloud, near, P, N, T, joints, H, arm_samples)
        if ambiguous:
            fit.verified = False
            fit.reasons.append("heading ambiguous: turned round, the robot explains the "
                               "surface as well")
        fit.starts = len(results)
        fit.flipped = best == 1
        return fit

    def _crop(self, cloud: np.ndarray, T: np.ndarray) -> np.ndarray:
        """Observed points within the box (grown by the margin) round the detection, any yaw."""
        cfg = self.cfg
        c_base = (self.box_min + self.box_max) / 2
        c = T[:3, :3] @ c_base + T[:3, 3]
        half = np.linalg.norm((self.box_max - self.box_min)[:2]) / 2 + cfg.crop_margin_m
        d = cloud[:, :2] - c[:2]
        zb = T[2, 3]
        m = ((d * d).sum(axis=1) < half * half) & (cloud[:, 2] > zb + self.box_min[2] - 0.2) \
            & (cloud[:, 2] < zb + self.box_max[2] + 0.3)
        near = cloud[m]
        if len(near) > cfg.max_observed:
            near = near[np.random.default_rng(0).choice(len(near), cfg.max_observed,
                                                        replace=False)]
        return near

    def _visible(self, Pw: np.ndarray) -> np.ndarray:
        """(M,) bool: model points (upright) not hidden by the model itself from the camera."""
        cfg = self.cfg
        r = np.linalg.norm(Pw, axis=1)
        az = np.arctan2(Pw[:, 1], Pw[:, 0])
        el = np.arcsin(np.clip(Pw[:, 2] / np.maximum(r, 1e-9), -1, 1))
        # Bins of equal angle, each wider than the model's sample spacing seen from here: a
        # finer bin would hold a back face's sample alone where the front face's fell beside.
        size = max(cfg.zbuffer_rad, 2.0 * cfg.model_voxel_m / max(float(r.min()), 0.3))
        # A dense grid over the model's angular extent (it subtends well under a radian or
        # two): cheaper than hashing. Azimuth wraps at +-pi only behind the camera's back.
        ia = np.floor((az - az.min()) / size).astype(np.int64)
        ie = np.floor((el - el.min()) / size).astype(np.int64)
        key = ia * (int(ie.max()) + 1) + ie
        nearest = np.full(int(key.max()) + 1, np.inf)
        np.minimum.at(nearest, key, r)
        return r <= nearest[key] + cfg.zbuffer_depth_m

    def _sight(self, cloud: np.ndarray, near: np.ndarray, P: np.ndarray, T0: np.ndarray,
               joints: dict[str, float] | None) -> _Sight | None:
        """What the fit may ask of the camera's rays (``FitConfig.occluders_hide``): the
        cloud's range image over every ray the model can take during the fit, and the box the
        robot fills; None where the fit looks at the model's self-occlusion only (the rule
        before 2026-12-18, or a camera too close to the robot for one window)."""
        cfg = self.cfg
        if not cfg.occluders_hide:
            return None
        q = np.concatenate([P @ T0[:3, :3].T + T0[:3, 3], near])
        d = q / np.linalg.norm(q, axis=1, keepdims=True)
        axis = d.mean(axis=0)
        axis /= np.linalg.norm(axis)
        if float((d @ axis).min()) < np.cos(np.radians(60)):
            return None
        # The window: where the start's model and the observed points near it are, grown by
        # as far as a fit moves (0.4 m at the first correspondences) seen from there.
        pad = 0.45 / max(float(np.linalg.norm(T0[:3, 3])), 0.5)
        lo, hi = self._box(joints)
        return _RangeImage.about(cloud, q, cfg.ray_rad, pad), lo, hi

    def _in_sight(self, sight: _Sight, Pw: np.ndarray, R: np.ndarray, t: np.ndarray,
                  d_max: float) -> np.ndarray:
        """(M,) bool: model points (upright, the pose R, t) the camera can see: their ray's
        cell or one beside it has a return (a sparse cloud leaves cells empty inside the
        image; outside it, none has one), and that return is not a nearer surface outside the
        robot's box. The box grows with the correspondence distance ``d_max``: a pose that
        far off still has the robot's own front face within it."""
        rays, lo, hi = sight
        diff, hit, by = rays.look(Pw)
        margin = max(self.cfg.occluder_margin_m, d_max)
        return by & ~self._occluded(Pw, diff, hit, R, t, lo, hi, margin)

    def _occluded(self, q: np.ndarray, diff: np.ndarray, hit: np.ndarray, R: np.ndarray,
                  t: np.ndarray, lo: np.ndarray, hi: np.ndarray, margin: float) -> np.ndarray:
        """(M,) bool: model points q (upright; the robot at R, t) whose ray's return (range
        ``diff`` from q, ``hit``) is a nearer surface outside the robot's box (lo, hi in the
        base frame, grown by ``margin``): something in front of the robot."""
        front = np.flatnonzero(hit & (diff < -self.cfg.on_surface_m))
        out = np.zeros(len(q), dtype=bool)
        if len(front):
            # The nearer return itself, on the model point's ray, in the base frame.
            r = np.linalg.norm(q[front], axis=1)
            local = (q[front] * ((r + diff[front]) / r)[:, None] - t) @ R
            inside = (local >= lo - margin).all(axis=1) & (local <= hi + margin).all(axis=1)
            out[front[~inside]] = True
        return out

    def _icp(self, tree: _Nearest, near: np.ndarray, P: np.ndarray, N: np.ndarray,
             params: np.ndarray, iters: int, corr: tuple[float, float],
             sight: _Sight | None = None
             ) -> tuple[np.ndarray, float, np.ndarray, int]:
        """4-DoF robust point-to-plane ICP -> (x, y, z, yaw), score (surface points within
        3 cm), information (4,4), visible model points. With ``sight`` (``_sight``) only the
        model's surface the camera can see takes part: a part outside the image or behind
        something nearer has nothing to pull towards, and what it would pull towards (the
        occluder, the image's edge) is not the robot."""
        cfg = self.cfg
        params = params.astype(np.float64).copy()
        H = np.zeros((4, 4))
        score = 0.0
        n_vis = 0
        for it in range(iters):
            d_max = corr[0] + (corr[1] - corr[0]) * it / max(iters - 1, 1)
            R = rot_z(params[3])
            Pw = P @ R.T + params[:3]
            Nw = N @ R.T
            if it % 3 == 0:
                vis = self._visible(Pw)
                if sight is not None:
                    vis[vis] = self._in_sight(sight, Pw[vis], R, params[:3], d_max)
            q, n = Pw[vis], Nw[vis]
            idx, ok = tree.query(q, d_max)
            if ok.sum() < 6:
                break
            q, n, o = q[ok], n[ok], near[idx[ok]]
            r = np.einsum("ij,ij->i", n, o - q)  # signed distance along the model's normal
            sigma = d_max / 3
            w = 1.0 / (1.0 + (r / sigma) ** 2) ** 2  # Geman-McClure
            c = q.mean(axis=0)
            lever = q - c
            J = np.column_stack([n, n[:, 0] * -lever[:, 1] + n[:, 1] * lever[:, 0]])
            H = (J * w[:, None]).T @ J
            g = (J * w[:, None]).T @ r
            try:
                delta = np.linalg.solve(H + 1e-6 * np.eye(4), g)
            except np.linalg.LinAlgError:
                break
            delta[3] = np.clip(delta[3], -0.3, 0.3)
            # Apply the increment about the visible surface's centroid c.
            Rd = rot_z(delta[3])
            t = Rd @ (params[:3] - c) + c + delta[:3]
            params = np.array([t[0], t[1], t[2], params[3] + delta[3]])
            # Surface explained, less half of what the pose shows unexplained: a count alone
            # favours poses that show more of the model, a share those that show little.
            explained = float(np.sum(np.abs(r) < 0.03))
            score = 1.5 * explained - 0.5 * float(vis.sum())
            n_vis = int(vis.sum())
            if np.abs(delta[:3]).max() < cfg.converged_m and abs(delta[3]) < cfg.converged_rad:
                break
        return params, score, H, n_vis

    def _arm_count(self, cloud: np.ndarray, T: np.ndarray) -> int:
        if self.arm_region is None:
            return 0
        centre, radius, z_lo, z_hi = self.arm_region
        local = (cloud - T[:3, 3]) @ T[:3, :3]  # base frame: R^T (p - t)
        d = local[:, :2] - centre
        m = ((d * d).sum(axis=1) < radius * radius) & (local[:, 2] > z_lo) & (local[:, 2] < z_hi)
        return int(m.sum())

    def _verify(self, cloud: np.ndarray, near: np.ndarray, P: np.ndarray,
                N: np.ndarray, T: np.ndarray, joints: dict[str, float] | None,
                H: np.ndarray, arm_samples: np.ndarray | None = None) -> PoseFit:
        cfg = self.cfg
        Pw = P @ T[:3, :3].T + T[:3, 3]
        vis = self._visible(Pw)
        q = Pw[vis]
        reasons: list[str] = []
        # Along the camera's rays: on, in front of, or behind each visible model point. The
        # measurements are z-buffered on a grid of ray directions (gnomonic, about the model's
        # mean direction): each cell keeps its nearest return, as the sensor's pixel would.
        # Without joints the shoulder (the arm's first link, which turns about the vertical
        # only) is asked the same: something must stand there, or be in front of it.
        shoulder = joints is None and self._shoulder is not None
        S = self._shoulder @ T[:3, :3].T + T[:3, 3] if shoulder else np.zeros((0, 3))
        covered = through = measured = hidden = 0
        arm_measured = arm_through = 0
        lo_box, hi_box = self._box(joints)
        if len(q):
            qs = np.concatenate([q, S])
            diff, hit = self._along_rays(cloud, qs)
            if cfg.occluders_hide:
                # The model's own rays only: for the shoulder's, something in front of it
                # still says that something stands there.
                occluded = self._occluded(q, diff[: len(q)], hit[: len(q)], T[:3, :3],
                                          T[:3, 3], lo_box, hi_box, cfg.occluder_margin_m)
                hidden = int(occluded.sum())
                hit = hit.copy()
                hit[: len(q)] &= ~occluded
            d_model, d_arm = diff[: len(q)][hit[: len(q)]], diff[len(q):][hit[len(q):]]
            if not shoulder and arm_samples is not None:
                # With joints the arm is in the model: its own measured rays are the evidence
                # that breaks the Husky's front-back symmetry.
                arm_vis = arm_samples[vis]
                d_arm = diff[: len(q)][hit[: len(q)] & arm_vis]
            measured = len(d_model)
            covered = int(np.sum(np.abs(d_model) < cfg.on_surface_m))
            through = int(np.sum(d_model > cfg.through_m))
            arm_measured, arm_through = len(d_arm), int(np.sum(d_arm > cfg.through_m))
        coverage = covered / max(measured, 1)
        seen_through = through / max(measured, 1)
        # Observed points in the rigid part's box (above the floor) that lie on the model.
        local = (near - T[:3, 3]) @ T[:3, :3]
        inbox = (local >= lo_box).all(axis=1) & (local <= hi_box).all(axis=1)
        if inbox.sum() > 0:
            model_tree = cKDTree(Pw)
            d_in, idx = model_tree.query(near[inbox], distance_upper_bound=cfg.on_surface_m)
            on = np.isfinite(d_in)
            inlier_frac = float(on.mean())
            # The residual along the surface normal: the distance to the nearest *sample*
            # would add up to half the sample spacing to a perfect fit.
            Nw = N @ T[:3, :3].T
            r = np.einsum("ij,ij->i", Nw[idx[on]], near[inbox][on] - Pw[idx[on]])
            rmse = float(np.sqrt(np.mean(r**2))) if on.any() else float("inf")
        else:
            inlier_frac, rmse = 0.0, float("inf")
        arm = None
        if shoulder:
            arm = arm_measured - arm_through  # shoulder rays not seen through
        n_vis = int(vis.sum())
        if n_vis < cfg.min_visible or measured < cfg.min_visible:
            reasons.append(f"too little of the robot in view ({measured} rays)")
        if coverage < cfg.min_coverage:
            reasons.append(f"coverage {coverage:.2f} < {cfg.min_coverage}")
        if inlier_frac < cfg.min_inlier_frac:
            reasons.append(f"inlier_frac {inlier_frac:.2f} < {cfg.min_inlier_frac}")
        if rmse > cfg.max_rmse_m:
            reasons.append(f"rmse {rmse:.3f} > {cfg.max_rmse_m}")
        if seen_through > cfg.max_seen_through:
            reasons.append(f"seen through {seen_through:.2f} > {cfg.max_seen_through}")
        if arm_samples is not None and joints is not None and arm_measured < cfg.min_arm_points:
            reasons.append(f"the arm is not in view ({arm_measured} rays): the heading is "
                           "ambiguous")
        if shoulder and arm_measured < cfg.min_arm_points:
            # The Husky alone is nearly symmetric: with its arm out of view the heading is a
            # guess, and a backwards robot is never a correct answer (ROBOT.md).
            reasons.append(f"the arm's mount is not in view ({arm_measured} rays): the "
                           "heading is ambiguous")
        elif shoulder and arm_through > cfg.max_arm_through * arm_measured:
            reasons.append(f"nothing above the arm's mount ({arm_through} of {arm_measured} "
                           "rays seen through it)")
        # Covariance: residual variance over the information, inflated for correlated errors.
        sigma2 = max(rmse if np.isfinite(rmse) else cfg.max_rmse_m, 0.003) ** 2
        try:
            cov = np.linalg.inv(H / sigma2 + 1e-9 * np.eye(4)) * cfg.cov_scale
        except np.linalg.LinAlgError:
            cov = np.diag([1.0, 1.0, 1.0, 1.0])
        return PoseFit(T_upright_base=T, cov=cov, rmse_m=rmse if np.isfinite(rmse) else 1.0,
                       inlier_frac=inlier_frac, coverage=coverage, seen_through=seen_through,
                       visible=n_vis, arm_points=arm, verified=not reasons, reasons=reasons,
                       hidden=hidden)

    def _box(self, joints: dict[str, float] | None) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) base-frame corners of where the robot stands, above the floor: the rigid
        part's box without joints (the arm's reach is unknown), with them the whole robot's."""
        lo = self.rigid_min.copy()
        lo[2] = max(lo[2], 0.04)  # the floor under the robot is not the robot
        if joints is not None:
            lo, hi = np.minimum(lo, self.box_min), np.maximum(self.rigid_max, self.box_max)
            lo[2] = 0.04
        else:
            hi = self.rigid_max
        return lo, hi

    def _along_rays(self, cloud: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For points q (M,3, upright): measured minus model range along each one's ray (M,),
        and whether that ray has a measurement (M,) bool."""
        return _RangeImage.about(cloud, q, self.cfg.ray_rad, 2 * self.cfg.ray_rad).lookup(q)

    def _fail(self, T: np.ndarray, why: str) -> PoseFit:
        return PoseFit(T_upright_base=T, cov=np.eye(4), rmse_m=1.0, inlier_frac=0.0,
                       coverage=0.0, seen_through=0.0, visible=0, arm_points=None,
                       verified=False, reasons=[why])

