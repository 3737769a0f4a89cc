"""Recording (``robocal serve --record DIR``): every validated frame, in the dataset format.

Record, label, train is a loop: the server writes what the headset sends, ``robocal label
DIR`` turns the server's detections into confirmed labels, ``robocal train --data DIR`` and
``robocal eval --data DIR`` read the result as they read any dataset (docs/dataset.md).

What is written, for each frame that passes the server's checks (a frame that a newer one
replaces before it runs is recorded too, without a label):

- ``frames/<id>.npz``: the depth exactly as the client sent it (or its points), its
  ``T_world_camera``, ``T_map_base`` and ``t``; ``sequence`` is the session;
- ``labels/<id>.json``: once the frame is answered, the server's best detection as a
  ``proposed`` label (source ``detector``, its ``score``; every detection under
  ``detections``). A label file that already exists (a person was quicker) is left alone.

Ids are ``<UTC start of the session>-<session id>-<n>`` (n from 000000): unique across
sessions and server runs, and they sort by time.

A dataset has one sensor (``meta.json``, ``lut.npy``), one ``world_up`` and one robot. The
first session fixes them for DIR. A later session whose sensor (size, depth unit and kind,
range, LUT), world_up or robot differ is recorded into ``DIR/sensor-<hash>/``, a dataset of
its own (train on it separately), and the log says so. Sessions that send points rather than
depth need no LUT and join DIR whatever its sensor; one that starts DIR gives it a 1 x 1
placeholder sensor.

Nothing here runs on the event loop but an append to a bounded queue: one writer thread
decodes and writes (``Dataset.write_frame`` / ``write_label``: temporary file + rename, so a
crash loses at most the file being written). A full queue (a disk slower than the stream)
leaves frames unrecorded, counted and logged, rather than slowing the server.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import queue
import re
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import T_from_list
from robocal.model.dataset import PROPOSED, Dataset, DepthFrame, Label, RobotLabel
from robocal.model.profiles import RobotProfile
from robocal.server.prep import CheckedInput, PrepLimits
from robocal.wire.codecs import CodecError, decode_array

log = logging.getLogger("robocal.recorder")

MAX_KEYS = 1024  # sessions remembered (a /v1/predict request is a session of one frame)
_SENSOR_FIELDS = ("width", "height", "depth_unit_m", "depth_kind", "min_m", "max_m")


def check_record_dir(root: Path) -> None:
    """Raises ValueError unless ``root`` is a dataset, an empty directory or not there yet:
    recording into a directory of other files would scatter a dataset among them."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ValueError(f"--record {root}: not a directory")
    if (root / "meta.json").exists():
        try:
            Dataset(root)
        except (ValueError, KeyError, OSError) as e:
            raise ValueError(f"--record {root}: not a readable dataset: {e}") from e
    elif root.exists() and any(root.iterdir()):
        raise ValueError(f"--record {root}: neither a dataset nor empty; record into a new "
                         "directory (or an existing dataset)")


@dataclass(frozen=True)
class RecordTag:
    """Where a frame is recorded: its session (the worker's key), id and sequence."""

    key: str
    frame_id: str
    sequence: str
    seq: int


def _safe(key: str) -> str:
    """A session key as a file-name-safe id part; /v1/predict's long keys shortened."""
    key = re.sub(r"[^A-Za-z0-9]+", "-", key).strip("-")
    return key[:20] or "session"


def placeholder_sensor() -> Sensor:
    """The sensor of a dataset of point clouds (no depth, so no LUT to keep)."""
    return Sensor(width=1, height=1, lut=np.full((1, 1, 2), np.nan, np.float32))


class Recorder:
    def __init__(self, root: str | Path, limits: PrepLimits, queue_size: int = 256) -> None:
        check_record_dir(Path(root))
        self.root = Path(root)
        self.limits = limits
        self.profile: RobotProfile | None = None
        self.generator: dict[str, Any] = {}
        self._q: queue.Queue[tuple[str, RecordTag, Any] | None] = queue.Queue(queue_size)
        self._sessions: OrderedDict[str, list[Any]] = OrderedDict()  # key -> [sequence, n]
        self._targets: OrderedDict[str, Dataset] = OrderedDict()  # key -> its dataset
        self._datasets: dict[Path, Dataset] = {}
        self.frames_written = self.labels_written = 0
        self.unrecorded = self.failures = 0
        self._thread = threading.Thread(target=self._run, name="robocal-recorder", daemon=True)

    # -- the event loop's side: never blocks ---------------------------------------------------

    def start(self) -> None:
        self._thread.start()

    def set_model(self, profile: RobotProfile, generator: dict[str, Any]) -> None:
        """The robot and server that the datasets' meta.json name (known once ready)."""
        self.profile, self.generator = profile, generator

    def new_tag(self, key: str, seq: int) -> RecordTag:
        s = self._sessions.get(key)
        if s is None:
            stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S")
            s = self._sessions[key] = [f"{stamp}-{_safe(key)}", 0]
            while len(self._sessions) > MAX_KEYS:
                self._sessions.popitem(last=False)
        tag = RecordTag(key, f"{s[0]}-{s[1]:06d}", s[0], seq)
        s[1] += 1
        return tag

    def frame(self, tag: RecordTag, checked: CheckedInput) -> None:
        self._put(("frame", tag, checked))

    def propose(self, tag: RecordTag, detections: Sequence[Any]) -> None:
        """The frame's answer: protocol Detections (world frame), best first."""
        self._put(("label", tag, list(detections)))

    def _put(self, item: tuple[str, RecordTag, Any]) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.unrecorded += 1
            if self.unrecorded == 1 or self.unrecorded % 100 == 0:
                log.warning("recording falls behind: %d frames or labels not recorded",
                            self.unrecorded)

    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued (up to ``timeout``), then stop the thread."""
        if not self._thread.is_alive():
            return
        try:
            self._q.put(None, timeout=timeout)
        except queue.Full:
            log.error("recorder: queue still full after %.0f s; frames lost", timeout)
            return
        self._thread.join(timeout)
        log.info("recorded %d frames and %d proposed labels into %s (%d not recorded, "
                 "%d failed)", self.frames_written, self.labels_written, self.root,
                 self.unrecorded, self.failures)

    # -- the writer thread ---------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            kind, tag, payload = item
            try:
                if kind == "frame":
                    self._write_frame(tag, payload)
                else:
                    self._write_label(tag, payload)
            except Exception:  # noqa: BLE001 - a recording failure must not stop the server
                self.failures += 1
                log.exception("recording %s %s failed", kind, tag.frame_id)

    def _write_frame(self, tag: RecordTag, checked: CheckedInput) -> None:
        msg = checked.msg
        depth = points = None
        try:
            if msg.depth is not None:
                a = msg.depth
                depth = decode_array(a.dtype, a.shape, a.codec, a.data,
                                     self.limits.max_array_bytes)
            else:
                a = msg.points
                points = decode_array(a.dtype, a.shape, a.codec, a.data,
                                      self.limits.max_array_bytes).astype(np.float32)
                points = points[np.isfinite(points).all(axis=1)]
        except CodecError as e:  # the worker tells the client; nothing worth keeping
            log.info("not recording %s: %s", tag.frame_id, e)
            return
        ds = self._target(tag.key, checked)
        if (ds.root / "frames" / f"{tag.frame_id}.npz").exists():
            log.error("not recording %s: a frame with that id exists", tag.frame_id)
            return
        ds.write_frame(DepthFrame(id=tag.frame_id, T_world_camera=checked.T_world_camera,
                                  t=float(msg.t), sequence=tag.sequence, depth=depth,
                                  points=points, T_map_base=checked.T_map_base))
        self.frames_written += 1

    def _write_label(self, tag: RecordTag, detections: list[Any]) -> None:
        ds = self._targets.get(tag.key)
        if ds is None or not (ds.root / "frames" / f"{tag.frame_id}.npz").exists():
            return  # its frame was not recorded
        if (ds.root / "labels" / f"{tag.frame_id}.json").exists():
            return  # a person labelled it already: theirs wins
        robots = [RobotLabel(T_from_list(d.T_world_base), np.asarray(d.size, float),
                             np.asarray(d.center, float)) for d in detections[:1]]
        extra: dict[str, Any] = {
            "score": float(detections[0].score) if detections else None,
            "detections": [d.model_dump(mode="json") for d in detections],
            "session": tag.key, "seq": tag.seq,
            "model": self.generator.get("model", {}).get("checkpoint")}
        ds.write_label(tag.frame_id, Label(status=PROPOSED, robots=robots, source="detector",
                                           extra=extra))
        self.labels_written += 1

    # -- which dataset a session goes to -------------------------------------------------------

    def _target(self, key: str, checked: CheckedInput) -> Dataset:
        ds = self._targets.get(key)
        if ds is None:
            ds = self._resolve(key, checked)
            self._targets[key] = ds
            while len(self._targets) > MAX_KEYS:
                self._targets.popitem(last=False)
        return ds

    def _open(self, root: Path) -> Dataset | None:
        if root not in self._datasets and (root / "meta.json").exists():
            self._datasets[root] = Dataset(root)
        return self._datasets.get(root)

    def _resolve(self, key: str, checked: CheckedInput) -> Dataset:
        if self.profile is None:
            raise RuntimeError("the recorder has no robot profile yet (model not ready)")
        sensor, up = checked.sensor, np.asarray(checked.world_up, dtype=np.float64)
        ds = self._open(self.root)
        if ds is None:
            return self._create(self.root, sensor, up)
        if self._compatible(ds, sensor, up):
            return ds
        sub = self.root / f"sensor-{self._digest(sensor, up)}"
        other = self._open(sub) or self._create(sub, sensor, up)
        if not self._compatible(other, sensor, up):
            raise RuntimeError(f"{sub} holds another sensor")
        log.warning("session %s: its sensor, world_up or robot differ from those of %s: "
                    "recording it into %s", key, self.root, sub)
        return other

    def _compatible(self, ds: Dataset, sensor: Sensor | None, up: np.ndarray) -> bool:
        p = self.profile
        if (ds.profile.name, ds.profile.box_min, ds.profile.box_max) != (p.name, p.box_min,
                                                                          p.box_max):
            return False
        if not np.allclose(ds.world_up, up, atol=1e-6):
            return False
        if sensor is None:  # points: no LUT involved
            return True
        same = all(getattr(ds.sensor, k) == getattr(sensor, k) for k in _SENSOR_FIELDS)
        return same and np.array_equal(ds.sensor.lut, sensor.lut, equal_nan=True)

    def _digest(self, sensor: Sensor | None, up: np.ndarray) -> str:
        h = hashlib.sha1()
        desc = {k: getattr(sensor, k) for k in _SENSOR_FIELDS} if sensor else "points"
        h.update(json.dumps([desc, np.round(up, 6).tolist(), self.profile.name]).encode())
        if sensor is not None:
            h.update(np.ascontiguousarray(sensor.lut).tobytes())
        return h.hexdigest()[:10]

    def _create(self, root: Path, sensor: Sensor | None, up: np.ndarray) -> Dataset:
        generator = {**self.generator, "recorder": "robocal serve --record",
                     "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                     "points_only": sensor is None}
        ds = Dataset.create(root, sensor or placeholder_sensor(), self.profile,
                            world_up=tuple(float(x) for x in up), generator=generator)
        self._datasets[root] = ds
        log.info("recording into %s", root)
        return ds
