"""The dataset format: synthetic renders, recorded sessions and hand labels share it.

    DIR/meta.json            format, version, sensor, robot profile, world_up, generator
    DIR/lut.npy              the sensor's LUT, float32 (H, W, 2)
    DIR/frames/<id>.npz      one frame: depth or points, poses, time (never rewritten)
    DIR/labels/<id>.json     its label, if any (rewritten atomically by the labeling tool)

See docs/dataset.md for every field. Frames are read one at a time: nothing holds the whole
dataset in memory.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import T_from_list, T_to_list, inv_T, transform_points
from robocal.geometry.upright import T_world_upright, label_to_upright
from robocal.model.profiles import RobotProfile

FORMAT = "robocal-dataset"
VERSION = 1
# Label states. Training and evaluation use "labelled" and "no_robot"; "proposed" is a
# detector's unconfirmed guess (recordings, pre-labels); "skipped" means a person passed on it.
LABELLED, NO_ROBOT, PROPOSED, SKIPPED = "labelled", "no_robot", "proposed", "skipped"
LABEL_STATES = (LABELLED, NO_ROBOT, PROPOSED, SKIPPED)


_UMASK = os.umask(0)
os.umask(_UMASK)


def write_atomic(path: Path, data: bytes) -> None:
    """Write a file so that a reader sees the old or the new content, never a torn one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; give what open() would
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass
class RobotLabel:
    """One robot in a frame, in the world frame: its base pose and its box."""

    T_world_base: np.ndarray  # (4,4)
    size: np.ndarray  # (3,) full sizes along base x, y, up
    center: np.ndarray  # (3,) box centre, world frame

    def to_json(self) -> dict:
        return {"T_world_base": T_to_list(self.T_world_base), "size": self.size.tolist(),
                "center": self.center.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> RobotLabel:
        return cls(T_from_list(d["T_world_base"]), np.asarray(d["size"], dtype=np.float64),
                   np.asarray(d["center"], dtype=np.float64))

    @classmethod
    def from_pose(cls, T_world_base: np.ndarray, profile: RobotProfile) -> RobotLabel:
        center = transform_points(T_world_base, profile.box_center_base[None])[0]
        return cls(T_world_base, profile.box_size.copy(), center)


@dataclass
class Label:
    status: str
    robots: list[RobotLabel] = field(default_factory=list)
    source: str = "synthetic"  # synthetic | tool | detector | ...
    extra: dict[str, Any] = field(default_factory=dict)  # visible_points, truth, score, ...

    def __post_init__(self) -> None:
        if self.status not in LABEL_STATES:
            raise ValueError(f"label status must be one of {LABEL_STATES}, got {self.status!r}")

    def to_json(self) -> dict:
        return {"version": VERSION, "status": self.status, "source": self.source,
                "robots": [r.to_json() for r in self.robots], **self.extra}

    @classmethod
    def from_json(cls, d: dict) -> Label:
        known = {"version", "status", "source", "robots"}
        return cls(status=d["status"], robots=[RobotLabel.from_json(r) for r in d["robots"]],
                   source=d.get("source", "unknown"),
                   extra={k: v for k, v in d.items() if k not in known})

    @property
    def usable(self) -> bool:
        """Whether training and evaluation may use it."""
        return self.status in (LABELLED, NO_ROBOT)


@dataclass
class DepthFrame:
    """One recorded or rendered depth frame: the image (or points), the camera pose, time.

    Not a coordinate frame (robocal.geometry.upright), nor the protocol's frame message.
    """

    id: str
    T_world_camera: np.ndarray  # (4,4)
    t: float  # seconds, sensor clock
    sequence: str
    depth: np.ndarray | None = None  # (H,W) uint16
    points: np.ndarray | None = None  # (N,3) float32, camera frame, when sent as points
    T_map_base: np.ndarray | None = None  # the robot's localisation, as reported
    robot_mask: np.ndarray | None = None  # (H,W) bool, the renderer's segmentation

    def camera_points(self, sensor: Sensor) -> np.ndarray:
        """(N,3) float32 points in the camera frame."""
        if self.points is not None:
            return self.points
        if self.depth is None:
            raise ValueError(f"frame {self.id} has neither depth nor points")
        return sensor.points(self.depth)


# The old name: server/recorder.py and tests/test_label_helpers.py import it.
Frame = DepthFrame


@dataclass
class Sample:
    """A frame as the detector sees it: upright points and upright boxes."""

    points: np.ndarray  # (N,3) float32, upright frame
    boxes: np.ndarray  # (K,7) float64, upright frame
    T_world_upright: np.ndarray  # (4,4)


class Dataset:
    """A dataset directory. Indexing by position gives frames in sorted id order."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        meta_path = self.root / "meta.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"{self.root} is not a dataset: no meta.json")
        self.meta = json.loads(meta_path.read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{meta_path}: not a {FORMAT} file")
        if self.meta.get("version", 0) > VERSION:
            raise ValueError(f"{meta_path}: version {self.meta['version']} is newer than {VERSION}")
        lut = np.load(self.root / self.meta.get("lut", "lut.npy"))
        self.sensor = Sensor.from_meta(self.meta["sensor"], lut)
        self.profile = RobotProfile.from_dict(self.meta["robot"])
        self.world_up = tuple(self.meta.get("world_up", (0.0, 1.0, 0.0)))
        self.ids = sorted(p.stem for p in (self.root / "frames").glob("*.npz"))

    @staticmethod
    def create(root: str | os.PathLike, sensor: Sensor, profile: RobotProfile,
               world_up=(0.0, 1.0, 0.0), generator: dict | None = None) -> Dataset:
        """Start a dataset directory (meta.json and lut.npy); frames are added later."""
        root = Path(root)
        (root / "frames").mkdir(parents=True, exist_ok=True)
        (root / "labels").mkdir(exist_ok=True)
        buf = _npy_bytes(sensor.lut)
        write_atomic(root / "lut.npy", buf)
        meta = {"format": FORMAT, "version": VERSION, "sensor": sensor.to_meta(),
                "lut": "lut.npy", "robot": profile.to_dict(), "world_up": list(world_up),
                "generator": generator or {}}
        write_atomic(root / "meta.json", json.dumps(meta, indent=2).encode())
        return Dataset(root)

    def __len__(self) -> int:
        return len(self.ids)

    def refresh(self) -> None:
        self.ids = sorted(p.stem for p in (self.root / "frames").glob("*.npz"))

    def frame(self, i: int | str) -> DepthFrame:
        fid = self.ids[i] if isinstance(i, int) else i
        with np.load(self.root / "frames" / f"{fid}.npz") as z:
            get = lambda k: z[k] if k in z.files else None  # noqa: E731
            T_mb = get("T_map_base")
            return DepthFrame(id=fid, T_world_camera=z["T_world_camera"].astype(np.float64),
                         t=float(z["t"]), sequence=str(z["sequence"]), depth=get("depth"),
                         points=get("points"),
                         T_map_base=None if T_mb is None else T_mb.astype(np.float64),
                         robot_mask=get("robot_mask"))

    def label(self, i: int | str) -> Label | None:
        fid = self.ids[i] if isinstance(i, int) else i
        path = self.root / "labels" / f"{fid}.json"
        if not path.exists():
            return None
        return Label.from_json(json.loads(path.read_text()))

    def write_frame(self, frame: DepthFrame) -> None:
        arrays: dict[str, Any] = {"T_world_camera": frame.T_world_camera,
                                  "t": np.float64(frame.t), "sequence": np.str_(frame.sequence)}
        for k in ("depth", "points", "T_map_base", "robot_mask"):
            v = getattr(frame, k)
            if v is not None:
                arrays[k] = v
        write_atomic(self.root / "frames" / f"{frame.id}.npz", npz_bytes(arrays))

    def write_label(self, fid: str, label: Label) -> None:
        data = json.dumps(label.to_json(), indent=1).encode()
        write_atomic(self.root / "labels" / f"{fid}.json", data)

    def sample(self, i: int | str, frame: DepthFrame | None = None,
               label: Label | None = None) -> Sample:
        """Upright points and boxes of a frame (its label's robots; none if unlabelled).

        frame, label: already read ones, so that a caller who has them reads no file twice.
        """
        frame = frame or self.frame(i)
        label = label if label is not None else self.label(frame.id)
        T_wu = T_world_upright(frame.T_world_camera, self.world_up)
        pts = transform_points(inv_T(T_wu) @ frame.T_world_camera,
                               frame.camera_points(self.sensor))
        boxes = [label_to_upright(T_wu, r.T_world_base, r.center, r.size)
                 for r in (label.robots if label is not None else [])]
        return Sample(points=pts.astype(np.float32), boxes=np.asarray(boxes).reshape(-1, 7),
                      T_world_upright=T_wu)

    def __iter__(self) -> Iterator[DepthFrame]:
        for fid in self.ids:
            yield self.frame(fid)


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def npz_bytes(arrays: dict[str, Any]) -> bytes:
    """A compressed .npz whose bytes depend only on the arrays (fixed zip timestamps), so that
    the same seed renders byte-identical files."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            b = io.BytesIO()
            np.lib.format.write_array(b, np.asanyarray(arr), allow_pickle=False)
            zf.writestr(info, b.getvalue())
    return buf.getvalue()
