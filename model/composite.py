"""Real backgrounds: the real depth frames of ``../shared/real/`` as robocal datasets.

Two kinds of dataset, one per real file (a dataset has one sensor, and the files' sensors
differ), each under ``OUT/<name>/``:

- **negatives** (``write_real_negatives``): every frame of the split as recorded, labelled
  ``no_robot`` (none of the recordings contains the robot), with ``T_world_camera`` chosen so
  that the dataset's ``world_up`` (0, 1, 0) is the frame's real gravity.
- **composites** (``write_composites``): the robot rendered with pybullet into real frames that
  show a floor, standing on that floor, z-composited with the real depth (real surfaces nearer
  than the robot hide it) and given Kinect-like noise, labelled with its true box.

The split between training and held-out frames is fixed (``SPLITS``, docs/real-data.md), so
that a held-out frame can never leak into training through a different seed or option. The
training frames split once more, for a run that selects on real frames it did not train on:
``train-fit`` and ``train-val`` (the last stretch of each training recording, HRT1's second
task) are disjoint and together are ``train``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robocal.geometry.boxes import box_corners
from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import inv_T, make_T, rot_z, transform_points
from robocal.geometry.upright import R_zup_from_yup
from robocal.model.dataset import LABELLED, NO_ROBOT, Dataset, DepthFrame, Label, RobotLabel
from robocal.model.profiles import RobotProfile, load_profile

GENERATOR_VERSION = "composite-1"
WORLD_UP = (0.0, 1.0, 0.0)  # the datasets' world is y up, like synth's (and HoloLens's)
SPLIT_NAMES = ("train", "heldout", "train-fit", "train-val")
KINDS = ("negatives", "composites")

TUM_ATTRIBUTION = ("TUM RGB-D benchmark, CC BY 4.0: J. Sturm, N. Engelhard, F. Endres, "
                   "W. Burgard, D. Cremers, 'A Benchmark for the Evaluation of RGB-D SLAM "
                   "Systems', IROS 2012")


@dataclass(frozen=True)
class Source:
    """One real file and how its frames split into training and held-out ones."""

    name: str  # the dataset's folder under OUT
    file: str
    licence: str
    # frame indices per split, from the file's length and its ``names``
    select: Callable[[int, np.ndarray | None], dict[str, list[int]]]
    splits: tuple[str, ...] = SPLIT_NAMES  # those it has frames in


def _with_val(train: list[int], heldout: list[int], val: set[int]) -> dict[str, list[int]]:
    return {"train": train, "heldout": heldout,
            "train-fit": [i for i in train if i not in val],
            "train-val": [i for i in train if i in val]}


def _ranges(train: range, heldout: range, val: range
            ) -> Callable[[int, np.ndarray | None], dict]:
    """val: the stretch of train kept back for validation (its end: one piece, as held-out
    stretches are, so that it is not interleaved with near-duplicates it trained on)."""
    def select(n: int, names: np.ndarray | None) -> dict[str, list[int]]:
        return _with_val([i for i in train if i < n], [i for i in heldout if i < n], set(val))
    return select


def _hrt1(n: int, names: np.ndarray | None) -> dict[str, list[int]]:
    # By task, never by frame: frames of one task are near-duplicates (4 s of one scene).
    assert names is not None
    task = [str(s).split("/")[0] for s in names]
    return _with_val([i for i, t in enumerate(task) if t in ("task_1_4s", "task_2_4s")],
                     [i for i, t in enumerate(task) if t == "task_3_4s"],
                     {i for i, t in enumerate(task) if t == "task_2_4s"})


def _heldout_only(n: int, names: np.ndarray | None) -> dict[str, list[int]]:
    return _with_val([], list(range(n)), set())


SPLITS: tuple[Source, ...] = (
    Source("tum_fr1_xyz", "tum_fr1_xyz.npz", TUM_ATTRIBUTION,
           _ranges(range(0, 100), range(100, 160), val=range(80, 100))),
    Source("tum_fr1_plant", "tum_fr1_plant.npz", TUM_ATTRIBUTION,
           _ranges(range(0, 26), range(26, 42), val=range(20, 26))),
    Source("hrt1", "hrt1_fetch_head_118.npz", "MIT, IRVLUTD/HRT1", _hrt1),
    Source("tum_fr2_desk", "tum_fr2_desk_slambook_ch7.npz",
           TUM_ATTRIBUTION + "; via gaoxiang12/slambook", _heldout_only, ("heldout",)),
    Source("azure_kinect", "azure_kinect_depth_frame0.npy", "MIT, etiennedub/pyk4a",
           _heldout_only, ("heldout",)),
)


# -- reading the real files -------------------------------------------------------------------


@dataclass
class RealFile:
    """One real recording, every frame with its gravity (and its floor, where it has one)."""

    name: str
    sensor: Sensor
    depth: np.ndarray  # (N, H, W) uint16 mm, planar
    T_world_camera: np.ndarray  # (N, 4, 4): world y is the frame's real gravity
    floor: np.ndarray  # (N, 4) [nx, ny, nz, h] in camera coords (n up, h camera height); NaN
    t: np.ndarray  # (N,) seconds
    names: list[str]
    gravity: str  # where the up vector came from
    sequences: list[str]  # per frame: frames that share a world share a sequence
    K: np.ndarray | None = None
    licence: str = ""
    file: str = ""
    extra: dict = field(default_factory=dict)
    # True where the file says nothing about its floor: a frame's floor is then fitted
    # (fit_floor); where the file has planes, NaN means the file's own fit found none.
    fit_floor: bool = False
    _field: np.ndarray | None = field(default=None, repr=False)

    @property
    def live_area(self) -> np.ndarray:
        """(H, W) bool: where the sensor can return at all. Kinect-class images have dead
        bands at their borders (rows and columns that are 0 in every frame); a robot drawn
        there would show what no real frame of this sensor can."""
        if self._field is None:
            valid = np.zeros(self.depth.shape[1:], dtype=np.float64)
            for d in self.depth:
                valid += d > 0
            valid /= len(self.depth)
            keep = np.zeros(valid.shape, dtype=bool)
            rows = np.nonzero(valid.mean(axis=1) >= 0.02)[0]
            cols = np.nonzero(valid.mean(axis=0) >= 0.02)[0]
            if len(rows) and len(cols):
                keep[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] = True
            self._field = keep
        return self._field

    def __len__(self) -> int:
        return len(self.depth)


def _R_align(up: np.ndarray) -> np.ndarray:
    """A rotation taking ``up`` (a z-up-ish frame's measured up) to the y-up world's +y.

    First the smallest rotation taking ``up`` to +z (it keeps the recording's heading), then
    z-up to y-up."""
    up = up / np.linalg.norm(up)
    ez = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(up, ez), float(up @ ez)
    if np.linalg.norm(v) < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + vx + vx @ vx / (1 + c)
    return R_zup_from_yup().T @ R


def T_world_camera_from_up(up_cam: np.ndarray) -> np.ndarray:
    """A camera pose in a y-up world from gravity alone (no trajectory): the world's y is
    ``up_cam``, its x the camera's x made horizontal, its origin the camera."""
    y = up_cam / np.linalg.norm(up_cam)
    x = np.array([1.0, 0.0, 0.0]) - y[0] * y
    if np.linalg.norm(x) < 0.3:  # camera rolled onto its side: its z made horizontal
        x = np.cross(y, np.array([0.0, 0.0, 1.0]) - y[2] * y)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    return make_T(np.stack([x, y, z]), np.zeros(3))  # rows: world axes in camera coords


def pinhole_sensor(K: np.ndarray, w: int, h: int) -> Sensor:
    return Sensor.from_intrinsics(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                                  float(K[1, 2]), depth_kind="planar", min_m=0.4, max_m=4.0)


def _floor_from_z0(T_g_cam: np.ndarray) -> np.ndarray:
    """The plane z = 0 of a z-up frame (HRT1's base: the floor) in camera coordinates."""
    n = T_g_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    return np.array([*n, T_g_cam[2, 3]])


def real_file_from_npz(path: str | Path, name: str, licence: str = "") -> RealFile:
    """A TUM-style or HRT1 .npz (``depth_mm``, ``K``, ``cam2world`` + ``world_up`` or
    ``cam2base``, or only ``up_cam``); a single frame (as tests/data's) gets a frame axis."""
    z = np.load(path)
    depth = z["depth_mm"]
    one = depth.ndim == 2
    depth = depth[None] if one else depth
    n, h, w = depth.shape

    def per_frame(key: str) -> np.ndarray | None:
        if key not in z.files:
            return None
        a = z[key].astype(np.float64)
        return a[None] if one else a

    K = z["K"].astype(np.float64)
    sensor = pinhole_sensor(K, w, h)
    names = [str(s) for s in (z["names"] if "names" in z.files else
                              [z["name"]] if "name" in z.files else range(n))]
    floor = per_frame("floor_plane_cam")
    c2w, c2b = per_frame("cam2world"), per_frame("cam2base")
    if c2w is not None:  # TUM: the trajectory in TUM's world, its up fitted from the floor
        R = make_T(_R_align(z["world_up"].astype(np.float64)), np.zeros(3))
        T_wc = np.stack([R @ T for T in c2w])
        gravity, sequences = "cam2world + world_up", [name] * n
    elif c2b is not None:  # HRT1: the camera in the robot's base frame, z up
        T_wc = np.stack([make_T(_R_align(np.array([0.0, 0, 1])), np.zeros(3)) @ T for T in c2b])
        gravity, sequences = "cam2base (z up)", [name] * n
        if floor is None:
            floor = np.stack([_floor_from_z0(T) for T in c2b])
    else:  # only gravity per frame (tum_fr2_desk): each frame its own world
        up = per_frame("up_cam")
        if up is None:
            raise ValueError(f"{path}: no cam2world, cam2base or up_cam: no gravity")
        T_wc = np.stack([T_world_camera_from_up(u) for u in up])
        gravity, sequences = "up_cam", [f"{name}-{i:04d}" for i in range(n)]
    fit = False
    if floor is None and c2w is not None and "floor_height_world" in z.files:
        up_w = z["world_up"].astype(np.float64)
        up_w /= np.linalg.norm(up_w)
        f = float(z["floor_height_world"])
        floor = np.stack([np.array([*(T[:3, :3].T @ up_w), up_w @ T[:3, 3] - f]) for T in c2w])
    if floor is None:
        floor, fit = np.full((n, 4), np.nan), True
    t = per_frame("timestamps")
    t = np.arange(n, dtype=np.float64) if t is None else t.reshape(n)
    return RealFile(name=name, sensor=sensor, depth=depth, T_world_camera=T_wc, floor=floor,
                    t=t, names=names, gravity=gravity, sequences=sequences, K=K,
                    licence=licence, file=Path(path).name, fit_floor=fit)


def _ransac_plane(pts: np.ndarray, rng: np.random.Generator, tol: float, iters: int,
                  accept: Callable[[np.ndarray], bool] = lambda n: True
                  ) -> tuple[np.ndarray, float, np.ndarray] | None:
    """The plane n.p + d = 0 with most inliers (among normals ``accept`` allows), refined."""
    best: tuple[int, np.ndarray, float] | None = None
    for _ in range(iters):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        nrm = np.cross(b - a, c - a)
        if np.linalg.norm(nrm) < 1e-9:
            continue
        nrm /= np.linalg.norm(nrm)
        if not accept(nrm):
            continue
        cnt = int(np.sum(np.abs(pts @ nrm - nrm @ a) < tol))
        if best is None or cnt > best[0]:
            best = (cnt, nrm, -float(nrm @ a))
    if best is None:
        return None
    inl = np.abs(pts @ best[1] + best[2]) < tol
    c = pts[inl].mean(axis=0)
    nrm = np.linalg.eigh(np.cov((pts[inl] - c).T))[1][:, 0]
    d = -float(nrm @ c)
    if d < 0:  # orient the normal towards the camera (the origin)
        nrm, d = -nrm, -d
    return nrm, d, np.abs(pts @ nrm + d) < tol


def estimate_up_from_desk(points: np.ndarray, seed: int = 0, max_tilt_deg: float = 40.0,
                          ) -> tuple[np.ndarray, dict] | None:
    """Gravity (camera coords) of a frame without poses, from its desk, or None if unsure.

    The desk is the largest plane whose normal is within ``max_tilt_deg`` of the image's up
    (-y: cameras are held roughly upright); up is its normal towards the camera. The largest
    plane overall is not used: in the Azure frame it is a side wall. The estimate is kept
    only if the desk holds >= 10 % of the points and a wall confirms it: a plane of >= 10 %
    that is perpendicular to it within 5 degrees.
    """
    rng = np.random.default_rng(seed)
    pts = points[rng.choice(len(points), min(len(points), 30000), replace=False)].astype(float)
    cos_max = np.cos(np.radians(max_tilt_deg))
    desk = _ransac_plane(pts, rng, 0.01, 600, lambda n: abs(n[1]) > cos_max)
    if desk is None or desk[2].mean() < 0.10:
        return None
    up, _, inl = desk
    wall = _ransac_plane(pts[~inl], rng, 0.015, 600, lambda n: abs(n @ up) < 0.2)
    if wall is None:
        return None
    frac = wall[2].sum() / len(pts)
    angle = float(np.degrees(np.arcsin(min(1.0, abs(wall[0] @ up)))))
    info = {"desk_frac": float(desk[2].mean()), "wall_frac": float(frac),
            "wall_desk_angle_off_90_deg": angle}
    if frac < 0.10 or angle > 5.0:
        return None
    return up, info


def azure_file(real_dir: Path, licence: str = "") -> RealFile | None:
    """The Azure Kinect frame, its gravity estimated from the desk (None if that fails)."""
    depth = np.load(real_dir / "azure_kinect_depth_frame0.npy")
    lut = np.load(real_dir / "azure_kinect_uv2xy.npy").astype(np.float32)
    h, w = depth.shape
    sensor = Sensor(width=w, height=h, lut=lut, depth_kind="planar", min_m=0.4, max_m=4.0)
    # The desk is seen at grazing angles right under the camera, mostly nearer than min_m:
    # the fit takes points from 0.1 m.
    near = Sensor(width=w, height=h, lut=lut, depth_kind="planar", min_m=0.1, max_m=4.0)
    est = estimate_up_from_desk(near.points(depth))
    if est is None:
        return None
    up, info = est
    return RealFile(name="azure_kinect", sensor=sensor, depth=depth[None],
                    T_world_camera=T_world_camera_from_up(up)[None],
                    floor=np.full((1, 4), np.nan), t=np.zeros(1), names=["frame0"],
                    gravity="desk plane (estimated)", sequences=["azure_kinect"],
                    licence=licence, file="azure_kinect_depth_frame0.npy",
                    extra={"up_cam": up.tolist(), **info})


def load_real(real_dir: str | Path, source: Source) -> RealFile | None:
    real_dir = Path(real_dir)
    if source.name == "azure_kinect":
        return azure_file(real_dir, source.licence)
    return real_file_from_npz(real_dir / source.file, source.name, source.licence)


def _check(real_dir: str | Path, split: str) -> Path:
    if split not in SPLIT_NAMES:
        raise ValueError(f"unknown split {split!r}: one of {list(SPLIT_NAMES)}")
    real_dir = Path(real_dir)
    if not real_dir.is_dir():
        raise FileNotFoundError(f"real data folder {real_dir}: no such directory")
    if not any((real_dir / s.file).is_file() for s in SPLITS):
        raise FileNotFoundError(f"real data folder {real_dir}: none of "
                                f"{', '.join(s.file for s in SPLITS)}")
    return real_dir


def _sources(real_dir: Path, split: str, left_out: dict[str, str]) -> list[Source]:
    """The split's files that are there (a missing one is recorded, not an error: a folder
    may hold a subset, as the tests' does)."""
    out = []
    for s in SPLITS:
        if split not in s.splits:
            continue
        if not (real_dir / s.file).is_file():
            left_out[s.name] = f"missing {s.file}"
            continue
        out.append(s)
    return out


def _selected(rf: RealFile, source: Source, split: str) -> list[int]:
    return source.select(len(rf), np.asarray(rf.names))[split]


def _new_dataset(root: Path, rf: RealFile, profile: RobotProfile, gen: dict) -> Dataset:
    if (root / "frames").exists() and any((root / "frames").iterdir()):
        raise FileExistsError(f"{root} already holds frames; choose a new directory")
    gen = {**gen, "source_file": rf.file, "licence": rf.licence, "gravity": rf.gravity,
           **({"gravity_estimate": rf.extra} if rf.extra else {})}
    return Dataset.create(root, rf.sensor, profile, world_up=WORLD_UP, generator=gen)


# -- negatives --------------------------------------------------------------------------------


def write_real_negatives(out: str | Path, real_dir: str | Path, split: str = "train",
                         profile: str = "husky_iiwa") -> dict:
    """Every real frame of ``split`` as a ``no_robot`` frame, one dataset per file."""
    real_dir = _check(real_dir, split)
    prof = load_profile(profile)
    out = Path(out)
    t0 = time.perf_counter()
    summary: dict = {"kind": "negatives", "split": split, "out": str(out), "datasets": {},
                     "left_out": {}}
    for source in _sources(real_dir, split, summary["left_out"]):
        rf = load_real(real_dir, source)
        if rf is None:
            summary["left_out"][source.name] = "no reliable gravity"
            continue
        idx = _selected(rf, source, split)
        root = out / source.name
        ds = _new_dataset(root, rf, prof, {"name": "robocal composite", "kind": "negatives",
                                           "version": GENERATOR_VERSION, "split": split,
                                           "frames": idx})
        for i in idx:
            ds.write_frame(DepthFrame(id=f"{i:04d}", T_world_camera=rf.T_world_camera[i],
                                      t=float(rf.t[i]), sequence=rf.sequences[i],
                                      depth=rf.depth[i]))
            ds.write_label(f"{i:04d}", Label(NO_ROBOT, [], source="real", extra={
                "real_file": rf.file, "frame_index": i, "real_name": rf.names[i],
                "gravity": rf.gravity}))
        summary["datasets"][source.name] = {"path": str(root), "frames": len(idx)}
    summary["frames"] = sum(d["frames"] for d in summary["datasets"].values())
    summary["seconds"] = time.perf_counter() - t0
    return summary


# -- composites -------------------------------------------------------------------------------


@dataclass
class CompositeConfig:
    distance_m: tuple[float, float] = (0.8, 3.5)  # camera to base origin, horizontal
    attempts: int = 60  # placements tried per composite before giving up
    min_floor_points: int = 1500  # real points on the floor plane for a frame to be used
    floor_tol_m: float = 0.03
    max_inside_points: int = 100  # real points inside the robot's parts: furniture
    inside_clearance_m: float = 0.06  # above the floor (its noise is not furniture)
    min_visible_points: int = 1000
    view_margin: float = 0.25  # base origins up to this share of the image outside it
    # The share of the robot's box (its 8 corners and centre) that must project into the
    # image. 0: any placement that leaves min_visible_points in view (a narrow-FOV recording's
    # floor shows mostly at the image's edges, so most robots are then cut by the frame);
    # 1: the whole box in view, as a headset user looking at the robot sees it.
    min_box_in_view: float = 0.0
    # Kinect-like structured light: noise in disparity (so sigma_z grows with z^2: 1.4 mm at
    # 1 m, Khoshelham & Elberink 2012), disparity quantised to 1/8 pixel, a 7.5 cm baseline.
    baseline_m: float = 0.075
    sigma_z_per_m2: float = 0.0014
    disparity_step_px: float = 0.125
    p_edge_dropout: float = 0.3
    p_dropout: float = 0.005
    shadow: bool = True  # the projector's shadow on the background left of the robot


def fit_floor(points: np.ndarray, up_cam: np.ndarray, tol: float = 0.03,
              min_points: int = 1500) -> np.ndarray | None:
    """[nx, ny, nz, h] of the floor (the lowest well-populated horizontal plane) or None.

    For frames whose file carries no ``floor_plane_cam`` (tests/data's one frame)."""
    up = up_cam / np.linalg.norm(up_cam)
    s = points @ up  # height relative to the camera
    hist, edges = np.histogram(s, bins=np.arange(s.min(), s.max() + 0.02, 0.02))
    good = np.nonzero(hist >= min_points / 3)[0]
    if len(good) == 0:
        return None
    h0 = 0.5 * (edges[good[0]] + edges[good[0] + 1])
    sel = np.abs(s - h0) < 2 * tol
    if sel.sum() < min_points:
        return None
    P = points[sel].astype(np.float64)
    c = P.mean(axis=0)
    n = np.linalg.eigh(np.cov((P - c).T))[1][:, 0]
    n = n if n @ up > 0 else -n
    if n @ up < np.cos(np.radians(10)):
        return None
    return np.array([*n, -float(n @ c)])


def frame_floor(rf: RealFile, i: int, cfg: CompositeConfig) -> np.ndarray | None:
    """The frame's floor plane if the floor is visible in it (enough real points on it)."""
    pts = rf.sensor.points(rf.depth[i]).astype(np.float64)
    fl = rf.floor[i]
    if not np.isfinite(fl).all():
        if not rf.fit_floor:
            return None
        up = rf.T_world_camera[i][:3, :3].T @ np.asarray(WORLD_UP)
        fl = fit_floor(pts, up, cfg.floor_tol_m, cfg.min_floor_points)
        if fl is None:
            return None
    on = np.abs(pts @ fl[:3] + fl[3]) < cfg.floor_tol_m
    return fl if on.sum() >= cfg.min_floor_points else None


def T_cam_floor(floor: np.ndarray) -> np.ndarray:
    """The floor frame G in camera coords: z up (the floor's normal), origin on the floor
    under the camera, x the optical axis made horizontal."""
    n = floor[:3] / np.linalg.norm(floor[:3])
    x = np.array([0.0, 0.0, 1.0]) - n[2] * n
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 0.3 else np.cross(
        np.array([0.0, 1.0, 0.0]), n)
    x /= np.linalg.norm(x)
    return make_T(np.stack([x, np.cross(n, x), n], axis=1), -floor[3] * n)


# The y-up world of the datasets from the z-up floor frame.
T_WORLD_FLOOR = make_T(R_zup_from_yup().T, np.zeros(3))


@dataclass
class Composite:
    depth: np.ndarray  # (H, W) uint16 mm: the real frame with the robot in it
    robot_mask: np.ndarray  # (H, W) bool: pixels where the robot is the nearer surface
    T_world_camera: np.ndarray
    T_world_base: np.ndarray
    T_floor_base: np.ndarray  # the robot in the floor frame G (the "map" here)
    joints: dict[str, float]
    visible_points: int
    placement: dict


class Compositor:
    """Renders the robot into one real file's frames (a pybullet scene with only the robot,
    seen through the file's own sensor)."""

    def __init__(self, rf: RealFile, profile: RobotProfile, cfg: CompositeConfig | None = None
                 ) -> None:
        from robocal.model.synth import Scene, SynthConfig

        if rf.K is None:
            raise ValueError(f"{rf.name}: composites need a pinhole K")
        self.rf, self.profile, self.cfg = rf, profile, cfg or CompositeConfig()
        # No reset(): a fresh scene has no floor plane and no room, only what we add.
        self.scene = Scene(profile, rf.sensor, SynthConfig(arm="random"))
        self.scene.add_robot()

    def close(self) -> None:
        self.scene.p.disconnect(physicsClientId=self.scene.cid)

    def __enter__(self) -> Compositor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _inside(self, P_floor: np.ndarray) -> int:
        """Real points inside any of the robot's links' boxes (furniture it would stand in)."""
        sc, p = self.scene, self.scene.p
        boxes = []
        for body in sc.robot_ids:
            for link in range(-1, p.getNumJoints(body, physicsClientId=sc.cid)):
                lo, hi = p.getAABB(body, link, physicsClientId=sc.cid)
                boxes.append((np.maximum(lo, [-1e9, -1e9, self.cfg.inside_clearance_m]), hi))
        lo_all = np.min([b[0] for b in boxes], axis=0)
        hi_all = np.max([b[1] for b in boxes], axis=0)
        cand = P_floor[np.all((P_floor >= lo_all) & (P_floor <= hi_all), axis=1)]
        hit = np.zeros(len(cand), dtype=bool)
        for lo, hi in boxes:
            hit |= np.all((cand >= lo) & (cand <= hi), axis=1)
        return int(hit.sum())

    def _box_in_view(self, T_camera_base: np.ndarray) -> float:
        """The share of the robot box's 8 corners and centre in front of the camera and
        inside the image."""
        prof, K = self.profile, self.rf.K
        assert K is not None
        box_base = np.r_[prof.box_center_base, prof.box_size, 0.0]
        p_base = np.vstack([box_corners(box_base), prof.box_center_base])
        P = transform_points(T_camera_base, p_base)
        h, w = self.rf.depth.shape[1:]
        z = np.maximum(P[:, 2], 1e-9)
        col, row = K[0, 0] * P[:, 0] / z + K[0, 2], K[1, 1] * P[:, 1] / z + K[1, 2]
        inside = (P[:, 2] > 0.1) & (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1)
        return float(inside.mean())

    def _noise(self, z: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Kinect-like depth on the robot's pixels (metres, 0 = no return)."""
        cfg, fx = self.cfg, float(self.rf.K[0, 0])  # type: ignore[index]
        fb = fx * cfg.baseline_m
        sigma_d = fb * cfg.sigma_z_per_m2  # disparity noise giving sigma_z = s * z^2
        disp = fb / np.where(mask, z, 1.0) + rng.normal(0.0, sigma_d, z.shape)
        disp = np.round(disp / cfg.disparity_step_px) * cfg.disparity_step_px
        out = np.where(mask & (disp > 0), fb / np.maximum(disp, 1e-6), 0.0)
        # Structured light fails at the silhouette (the pattern breaks up there): some edge
        # pixels return nothing, and a few random ones.
        pad = np.pad(mask, 1, constant_values=False)
        h, w = mask.shape
        edge = mask & ~np.all([pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                               for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
        drop = (edge & (rng.random(z.shape) < cfg.p_edge_dropout)) | \
            (mask & (rng.random(z.shape) < cfg.p_dropout))
        out[drop] = 0.0
        return out

    def place(self, i: int, rng: np.random.Generator, floor: np.ndarray | None = None
              ) -> Composite | None:
        """One placement of the robot in frame ``i`` (None: no acceptable one found)."""
        rf, cfg, sc = self.rf, self.cfg, self.scene
        floor = frame_floor(rf, i, cfg) if floor is None else floor
        if floor is None:
            return None
        K = rf.K
        assert K is not None
        h, w = rf.depth[i].shape
        real = rf.depth[i]
        T_camera_floor = T_cam_floor(floor)
        T_floor_camera = inv_T(T_camera_floor)
        P_floor = transform_points(T_floor_camera, rf.sensor.points(real).astype(np.float64))
        cam_h = float(T_floor_camera[2, 3])
        m = cfg.view_margin
        for attempt in range(1, cfg.attempts + 1):
            col = rng.uniform(-m * w, (1 + m) * w)
            row = rng.uniform(-m * h, (1 + m) * h)
            yaw = float(rng.uniform(-np.pi, np.pi))
            joints = sc.arm_path(rng, 1)[0]
            ray_camera = np.array([(col - K[0, 2]) / K[0, 0], (row - K[1, 2]) / K[1, 1], 1.0])
            ray = T_floor_camera[:3, :3] @ ray_camera
            if ray[2] >= -1e-6:
                continue  # above the horizon: never meets the floor
            xy = (T_floor_camera[:3, 3] + ray * (-cam_h / ray[2]))[:2]
            dist = float(np.linalg.norm(xy - T_floor_camera[:2, 3]))
            if not cfg.distance_m[0] <= dist <= cfg.distance_m[1]:
                continue
            T_floor_base = make_T(rot_z(yaw), [xy[0], xy[1], 0.0])
            if (cfg.min_box_in_view > 0 and self._box_in_view(T_camera_floor @ T_floor_base)
                    < cfg.min_box_in_view):
                continue
            sc.set_robot_pose(T_floor_base)
            sc.set_joints(joints)
            inside = self._inside(P_floor)
            if inside > cfg.max_inside_points:
                continue
            rdist, ids = sc.render(T_floor_camera)
            hit = np.isin(ids, list(sc.robot_ids)) & np.isfinite(rdist) & rf.live_area
            if hit.sum() < cfg.min_visible_points:
                continue
            z = np.where(hit, rdist / sc.ray_norm, 0.0)  # radial -> planar (the z coordinate)
            noisy = self._noise(z, hit, rng)
            units = np.clip(np.round(noisy * 1000.0), 0, 65535).astype(np.uint16)
            # z-buffer: the robot wins where it is nearer than the real surface or where the
            # real sensor saw nothing; a dropped-out robot pixel in front reads 0.
            wins = hit & ((real == 0) | (units < real) | ((units == 0) & (z * 1000 < real)))
            out = np.where(wins, units, real)
            if cfg.shadow:
                out = self._shadow(out, wins, z, real)
            dm = out.astype(np.float64) / 1000.0
            visible = int(np.sum(wins & (out > 0) & (dm >= rf.sensor.min_m)
                                 & (dm <= rf.sensor.max_m)))
            if visible < cfg.min_visible_points:
                continue
            return Composite(
                depth=out, robot_mask=wins, T_world_camera=T_WORLD_FLOOR @ T_floor_camera,
                T_world_base=T_WORLD_FLOOR @ T_floor_base, T_floor_base=T_floor_base, joints=joints,
                visible_points=visible,
                placement={"floor_xy_m": [float(xy[0]), float(xy[1])], "yaw": yaw,
                           "distance_m": dist, "attempts": attempt, "inside_points": inside,
                           "rendered_pixels": int(hit.sum()), "floor_plane_cam":
                           [float(v) for v in floor]})
        return None

    def _shadow(self, out: np.ndarray, wins: np.ndarray, z: np.ndarray, real: np.ndarray
                ) -> np.ndarray:
        """The projector's shadow: background just left of the robot gets no pattern, over
        f b (1/z_robot - 1/z_background) pixels (the projector sits beside the camera)."""
        fb = float(self.rf.K[0, 0]) * self.cfg.baseline_m  # type: ignore[index]
        out = out.copy()
        zr = np.where(wins, z, 0.0)
        zb = real.astype(np.float64) / 1000.0
        for s in range(1, 40):
            src = zr[:, s:]  # the robot pixel s to the right of the shadowed one
            dst = zb[:, :-s]
            shade = (src > 0) & ~wins[:, :-s] & (dst > 0) & \
                (fb * (1.0 / np.maximum(src, 1e-3) - 1.0 / np.maximum(dst, 1e-3)) > s)
            out[:, :-s][shade] = 0
        return out


def write_composites(out: str | Path, real_dir: str | Path, split: str = "train",
                     per_frame: int = 3, seed: int = 0, profile: str = "husky_iiwa",
                     cfg: CompositeConfig | None = None,
                     progress: Callable[[int], None] | None = None) -> dict:
    """The robot rendered into the split's real frames that show a floor: ``per_frame``
    placements per frame, one dataset per file; deterministic for a seed (each placement
    draws from its own stream, [seed, file, frame, k])."""
    real_dir = _check(real_dir, split)
    if per_frame < 1:
        raise ValueError(f"per_frame must be >= 1, got {per_frame}")
    cfg = cfg or CompositeConfig()
    prof = load_profile(profile)
    out = Path(out)
    t0 = time.perf_counter()
    summary: dict = {"kind": "composites", "split": split, "out": str(out), "seed": seed,
                     "per_frame": per_frame, "datasets": {}, "left_out": {}}
    for source in _sources(real_dir, split, summary["left_out"]):
        code = SPLITS.index(source)  # the file's own random stream, whatever else is there
        if source.name == "azure_kinect":
            summary["left_out"][source.name] = "no floor in view (a desk), no pinhole K"
            continue
        rf = load_real(real_dir, source)
        assert rf is not None
        idx = [i for i in _selected(rf, source, split) if frame_floor(rf, i, cfg) is not None]
        if not idx:
            summary["left_out"][source.name] = "no frame of the split shows the floor"
            continue
        root = out / source.name
        ds = _new_dataset(root, rf, prof, {"name": "robocal composite", "kind": "composites",
                                           "version": GENERATOR_VERSION, "split": split,
                                           "seed": seed, "per_frame": per_frame,
                                           "frames": idx, "config": vars(cfg)})
        n = failed = 0
        with Compositor(rf, prof, cfg) as comp:
            for i in idx:
                floor = frame_floor(rf, i, cfg)
                for k in range(per_frame):
                    c = comp.place(i, np.random.default_rng([seed, code, i, k]), floor)
                    if c is None:
                        failed += 1
                        continue
                    write_composite(ds, rf, i, k, c)
                    n += 1
                if progress:
                    progress(1)
        summary["datasets"][source.name] = {"path": str(root), "frames": n,
                                            "background_frames": len(idx),
                                            "failed_placements": failed}
    summary["frames"] = sum(d["frames"] for d in summary["datasets"].values())
    summary["seconds"] = time.perf_counter() - t0
    return summary


def write_composite(ds: Dataset, rf: RealFile, i: int, k: int, c: Composite) -> str:
    fid = f"{i:04d}_{k}"
    ds.write_frame(DepthFrame(id=fid, T_world_camera=c.T_world_camera, t=float(rf.t[i]),
                              sequence=f"{rf.name}-{fid}", depth=c.depth,
                              T_map_base=c.T_floor_base, robot_mask=c.robot_mask))
    extra = {"real_file": rf.file, "frame_index": i, "real_name": rf.names[i],
             "joints": c.joints, "visible_points": c.visible_points, "placement": c.placement,
             # the map is the floor frame: the robot's reported pose is the truth here
             "truth": {"T_map_world": inv_T(T_WORLD_FLOOR).reshape(16).tolist(),
                       "T_map_base": c.T_floor_base.reshape(16).tolist()}}
    ds.write_label(fid, Label(LABELLED, [RobotLabel.from_pose(c.T_world_base, ds.profile)],
                              source="composite", extra=extra))
    return fid
