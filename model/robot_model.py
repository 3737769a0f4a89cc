"""The robot's geometric model: surface points with normals sampled from its URDFs' meshes.

    rm = load_robot_model(profile)                 # cached beside the profile
    P, N, moving = rm.surface(joints=None)         # (M,3), (M,3), (M,) bool, base frame

Every link's visual geometry (meshes, boxes, cylinders, spheres) is sampled once, in the link's
own frame, and kept with the kinematic tree of the profile's URDFs. ``surface`` poses the links
by forward kinematics: links that hang only from fixed joints (and from continuous joints, the
wheels, whose surface turns onto itself) are rigid and always present; links behind a revolute
or prismatic joint (the arm) are posed from ``joints`` (URDF joint names, radians or metres)
and left out when ``joints`` is None, because their pose is unknown then.

The cache (``<profile>.model.npz`` beside the profile JSON, or in ``ROBOCAL_CACHE_DIR``) is
keyed by a hash of the profile, the URDF texts and the sampling settings, so a user's own robot
gets its model on first use with no extra step, and an edited URDF is resampled. Building needs
``trimesh`` to read meshes; loading a cache needs numpy only.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robocal.geometry.transforms import axis_angle_to_R, make_T, rpy_to_R
from robocal.model.profiles import BUILTIN_DIR, RobotProfile

SPACING_M = 0.015  # surface sample spacing: finer than the sensor's footprint at 1 m
CACHE_VERSION = 1


@dataclass(frozen=True)
class Joint:
    name: str
    kind: str  # fixed | continuous | revolute | prismatic
    parent: int  # link index
    child: int
    T_parent_joint: np.ndarray  # (4,4) the joint's origin in the parent link
    axis: np.ndarray  # (3,) in the joint frame
    lower: float
    upper: float
    default: float  # the profile's pose for this joint (transport pose), 0 if none


@dataclass
class RobotModel:
    """Links sampled in their own frames plus the kinematic tree that places them.

    ``link_points[i]``/``link_normals[i]``: (K_i,3) float32 in link i's frame.
    ``roots``: (link index, T_base_root) for each URDF part. ``joints``: parent-to-child.
    """

    name: str
    link_names: list[str]
    link_points: list[np.ndarray]
    link_normals: list[np.ndarray]
    roots: list[tuple[int, np.ndarray]]
    joints: list[Joint]

    @property
    def movable(self) -> list[Joint]:
        return [j for j in self.joints if j.kind in ("revolute", "prismatic")]

    def link_poses(self, joints: dict[str, float] | None) -> tuple[list[np.ndarray | None],
                                                                   np.ndarray]:
        """Each link's pose in the base frame, and whether it moves with an unknown joint.

        Returns (T_base_link per link, (L,) bool ``moving``). With ``joints`` None, a movable
        joint's child gets the profile's default angle and ``moving`` True (its pose is a
        guess); with ``joints`` given, a movable joint missing from it raises ValueError.
        """
        L = len(self.link_names)
        poses: list[np.ndarray | None] = [None] * L
        moving = np.zeros(L, dtype=bool)
        for idx, T in self.roots:
            poses[idx] = T
        children: dict[int, list[Joint]] = {}
        for j in self.joints:
            children.setdefault(j.parent, []).append(j)
        stack = [idx for idx, _ in self.roots]
        while stack:
            p = stack.pop()
            for j in children.get(p, []):
                q = j.default
                unknown = False
                if j.kind in ("revolute", "prismatic"):
                    if joints is None:
                        unknown = True
                    elif j.name in joints:
                        q = float(joints[j.name])
                    else:
                        raise ValueError(f"joints has no value for {j.name!r}")
                elif j.kind == "continuous":
                    q = 0.0  # wheels: their surface turns onto itself
                poses[j.child] = poses[p] @ j.T_parent_joint @ _joint_motion(j, q)
                moving[j.child] = moving[p] or unknown
                stack.append(j.child)
        return poses, moving

    def surface(self, joints: dict[str, float] | None = None, *, include_moving: bool = False
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Posed surface in the base frame: points (M,3), unit normals (M,3), moving (M,) bool.

        Links whose pose is unknown (``joints`` None) are left out unless ``include_moving``.
        """
        poses, moving = self.link_poses(joints)
        P, N, M = [], [], []
        for i, T in enumerate(poses):
            if T is None or len(self.link_points[i]) == 0:
                continue
            if moving[i] and not include_moving:
                continue
            R, t = T[:3, :3], T[:3, 3]
            P.append(self.link_points[i] @ R.T.astype(np.float32) + t.astype(np.float32))
            N.append(self.link_normals[i] @ R.T.astype(np.float32))
            M.append(np.full(len(self.link_points[i]), moving[i]))
        if not P:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, bool)
        return np.concatenate(P), np.concatenate(N), np.concatenate(M)

    def joint_names(self) -> list[str]:
        return [j.name for j in self.movable]


def _joint_motion(j: Joint, q: float) -> np.ndarray:
    if j.kind in ("revolute", "continuous"):
        return make_T(axis_angle_to_R(j.axis, q), (0.0, 0.0, 0.0))
    if j.kind == "prismatic":
        return make_T(np.eye(3), j.axis * q)
    return np.eye(4)


def _numbers(text: str) -> list[float]:
    # xacro leftovers in shipped URDFs (husky.urdf: "$(optenv HUSKY_IMU_XYZ 0.19 0 0.149)"):
    # the default after the variable's name is what a plain URDF reader would get.
    text = re.sub(r"\$\(optenv\s+\S+\s+([^)]*)\)", r"\1", text)
    return [float(v) for v in text.split()]


def _origin(el: ET.Element | None) -> np.ndarray:
    if el is None:
        return np.eye(4)
    return make_T(rpy_to_R(*_numbers(el.get("rpy", "0 0 0"))), _numbers(el.get("xyz", "0 0 0")))


# --- building: URDF + meshes -> samples -------------------------------------------------------


def _sample_geometry(geom: ET.Element, urdf_dir: Path, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray]:
    """A visual's geometry -> (K,3) points, (K,3) normals in the visual's frame."""
    import trimesh  # building only; a cached model needs numpy alone

    child = next(iter(geom), None)
    if child is None:
        return np.zeros((0, 3)), np.zeros((0, 3))
    if child.tag == "mesh":
        path = urdf_dir / child.get("filename", "").removeprefix("package://")
        mesh = trimesh.load(path, force="mesh", process=True)
        scale = [float(v) for v in child.get("scale", "1 1 1").split()]
        mesh.apply_scale(scale)
    elif child.tag == "box":
        mesh = trimesh.creation.box(extents=[float(v) for v in child.get("size").split()])
    elif child.tag == "cylinder":
        mesh = trimesh.creation.cylinder(radius=float(child.get("radius")),
                                         height=float(child.get("length")))
    elif child.tag == "sphere":
        mesh = trimesh.creation.icosphere(radius=float(child.get("radius")))
    else:
        return np.zeros((0, 3)), np.zeros((0, 3))
    # Dense area-weighted samples, then one per voxel of SPACING_M: an even surface density
    # whatever the mesh's triangulation.
    n = int(np.clip(mesh.area / SPACING_M**2 * 4, 200, 400_000))
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    nrm = mesh.face_normals[face]
    keep = voxel_first(pts, SPACING_M)
    return pts[keep], nrm[keep]


def voxel_first(pts: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first), in input order."""
    keys = np.floor(pts / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def build_robot_model(profile: RobotProfile, seed: int = 0) -> RobotModel:
    """Sample every link of every part of ``profile`` (needs trimesh and the URDF files)."""
    rng = np.random.default_rng(seed)
    names: list[str] = []
    pts: list[np.ndarray] = []
    nrms: list[np.ndarray] = []
    roots: list[tuple[int, np.ndarray]] = []
    joints: list[Joint] = []
    for part in profile.parts:
        urdf = Path(profile.resolve_urdf(part))
        tree = ET.parse(urdf).getroot()
        index: dict[str, int] = {}
        for link in tree.findall("link"):
            index[link.get("name")] = len(names)
            names.append(f"{urdf.stem}:{link.get('name')}")
            P, N = [], []
            for vis in link.findall("visual"):
                T = _origin(vis.find("origin"))
                geom = vis.find("geometry")
                if geom is None:
                    continue
                p, n = _sample_geometry(geom, urdf.parent, rng)
                P.append(p @ T[:3, :3].T + T[:3, 3])
                N.append(n @ T[:3, :3].T)
            pts.append(np.concatenate(P).astype(np.float32) if P else np.zeros((0, 3), np.float32))
            nrms.append(np.concatenate(N).astype(np.float32) if N else np.zeros((0, 3), np.float32))
        movable = 0
        children = set()
        for j in tree.findall("joint"):
            kind = j.get("type", "fixed")
            lim = j.find("limit")
            lower = float(lim.get("lower", 0)) if lim is not None else 0.0
            upper = float(lim.get("upper", 0)) if lim is not None else 0.0
            default = 0.0
            if kind in ("revolute", "prismatic"):
                if movable < len(part.joints):
                    default = float(part.joints[movable])
                movable += 1
            axis_el = j.find("axis")
            axis = np.array([float(v) for v in (axis_el.get("xyz", "1 0 0") if axis_el is not None
                                                 else "1 0 0").split()])
            child = index[j.find("child").get("link")]
            children.add(child)
            joints.append(Joint(j.get("name"), kind, index[j.find("parent").get("link")], child,
                                _origin(j.find("origin")), axis, lower, upper, default))
        root = next(i for i in index.values() if i not in children)
        roots.append((root, make_T(rpy_to_R(*part.rpy), part.xyz)))
    return RobotModel(profile.name, names, pts, nrms, roots, joints)


# --- cache ------------------------------------------------------------------------------------


def _cache_key(profile: RobotProfile) -> str:
    h = hashlib.sha256(json.dumps(profile.to_dict(), sort_keys=True).encode())
    h.update(f"v{CACHE_VERSION} spacing {SPACING_M}".encode())
    for part in profile.parts:
        h.update(Path(profile.resolve_urdf(part)).read_bytes())
    return h.hexdigest()[:16]


def _cache_path(profile: RobotProfile) -> Path:
    """ROBOCAL_CACHE_DIR if set; else beside the profile's JSON (a built-in one by name, for a
    profile read from a checkpoint); else the user's cache folder."""
    name = f"{profile.name}.model.npz"
    env = os.environ.get("ROBOCAL_CACHE_DIR")
    if env:
        return Path(env) / name
    if profile.source:
        return Path(profile.source).with_suffix(".model.npz")
    if (BUILTIN_DIR / f"{profile.name}.json").exists():
        return BUILTIN_DIR / name
    return Path.home() / ".cache" / "robocal" / name


def save_robot_model(rm: RobotModel, path: Path, key: str) -> None:
    """Atomically: a reader never sees half a cache."""
    arrays: dict[str, np.ndarray] = {}
    for i in range(len(rm.link_names)):
        arrays[f"p{i}"] = rm.link_points[i]
        arrays[f"n{i}"] = rm.link_normals[i]
    meta = {
        "key": key, "name": rm.name, "links": rm.link_names,
        "roots": [[i, T.tolist()] for i, T in rm.roots],
        "joints": [{"name": j.name, "kind": j.kind, "parent": j.parent, "child": j.child,
                    "T": j.T_parent_joint.tolist(), "axis": j.axis.tolist(), "lower": j.lower,
                    "upper": j.upper, "default": j.default} for j in rm.joints],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)


def _read_cache(path: Path) -> tuple[str, RobotModel]:
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        n = len(meta["links"])
        pts = [z[f"p{i}"] for i in range(n)]
        nrms = [z[f"n{i}"] for i in range(n)]
    joints = [Joint(j["name"], j["kind"], j["parent"], j["child"], np.array(j["T"]),
                    np.array(j["axis"]), j["lower"], j["upper"], j["default"])
              for j in meta["joints"]]
    roots = [(int(i), np.array(T)) for i, T in meta["roots"]]
    return meta["key"], RobotModel(meta["name"], meta["links"], pts, nrms, roots, joints)


def load_robot_model(profile: RobotProfile) -> RobotModel:
    """The profile's model from its cache, (re)built and cached when missing or stale.

    Where the URDFs cannot be read (a server image without them), a present cache is used as
    it is.
    """
    path = _cache_path(profile)
    try:
        key = _cache_key(profile)
    except (OSError, ImportError):
        key = None  # URDFs not here: trust the shipped cache
    if path.exists():
        cached_key, rm = _read_cache(path)
        if key is None or cached_key == key:
            return rm
    if key is None:
        raise FileNotFoundError(f"no geometric model cache {path} and the URDFs of "
                                f"{profile.name!r} cannot be read to build one")
    rm = build_robot_model(profile)
    with contextlib.suppress(OSError):  # a read-only install: use the model uncached
        save_robot_model(rm, path, key)
    return rm


# --- mirror symmetry ----------------------------------------------------------------------------

# A robot counts as mirror-symmetric about its base's x-z plane when at most MAX_MIRROR_GAP of
# its rigid surface lies more than MIRROR_TOL_M from the surface reflected (y -> -y).
# husky_iiwa: 0.01 % at 3 cm (its arm sits on the base's centre line).
MIRROR_TOL_M = 0.03
MAX_MIRROR_GAP = 0.01


def mirror_gap(rm: RobotModel, tol: float = MIRROR_TOL_M) -> float:
    """The share of the robot's rigid surface (the links that never move) whose reflection
    through the base's x-z plane lies more than ``tol`` (m) from that surface: 0 for a robot
    symmetric about it. Mirroring a cloud (the first stage's flips, ``train-roi --mirror``,
    ``export --roi-mirror``) is valid only for such a robot: a mirrored robot must be the
    robot at another pose. (The arm's mirrored pose must also be one it can take, as
    husky_iiwa's is; that is not checked here.)"""
    from scipy.spatial import cKDTree

    P, _, _ = rm.surface()
    if not len(P):
        return 0.0
    d, _ = cKDTree(P).query(P * np.array([1.0, -1.0, 1.0], np.float32))
    return float(np.mean(d > tol))


def _profile_mirror_gap(profile: RobotProfile) -> float | None:
    """``mirror_gap`` of the profile's model; None (with a warning) where the model can be
    neither read nor built here: no URDFs and no cache, or a cache or URDF that does not
    parse. A check that cannot be made must not stop what ran before it existed."""
    try:
        return mirror_gap(load_robot_model(profile))
    except Exception as e:  # noqa: BLE001 - any failure to get the model: not checked
        warnings.warn(f"{profile.name!r}: its model could not be loaded ({e}); its mirror "
                      "symmetry is not checked", stacklevel=3)
        return None


def mirror_symmetric(profile: RobotProfile) -> bool | None:
    """Whether the profile's robot is mirror-symmetric (``mirror_gap`` <= MAX_MIRROR_GAP);
    None where its model cannot be had here (``_profile_mirror_gap``)."""
    gap = _profile_mirror_gap(profile)
    return None if gap is None else gap <= MAX_MIRROR_GAP


def require_mirror_symmetric(profile: RobotProfile, what: str) -> None:
    """ValueError unless the profile's robot is mirror-symmetric (an unknown one passes: a
    server image may lack the URDFs, and the built-in robot is symmetric)."""
    gap = _profile_mirror_gap(profile)
    if gap is not None and gap > MAX_MIRROR_GAP:
        raise ValueError(f"{what} mirrors the robot, and {profile.name!r} is not symmetric "
                         f"about its base's x-z plane ({100 * gap:.1f} % of its rigid surface "
                         f"is more than {100 * MIRROR_TOL_M:.0f} cm from its mirror image): a "
                         "mirrored robot would be one that does not exist")

