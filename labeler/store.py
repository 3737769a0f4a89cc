"""The labeling tool's view of a dataset: frames as world clouds, labels read and written.

Everything the tool shows and computes is in the **world** frame (the frame labels are stored
in): clouds, clicks, boxes. Labels go through ``Dataset.write_label`` (temporary file +
``os.replace``), one file per frame id, so a crash loses at most the label being written and
a label never lands on another frame.
"""

from __future__ import annotations

import datetime as dt
import os
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import robocal
from robocal.geometry.transforms import transform_points
from robocal.labeler.geometry import (
    DEFAULT_CONFIG,
    CornerBox,
    GeometryConfig,
    box_from_corners,
    turn_box,
)
from robocal.model.dataset import LABELLED, NO_ROBOT, PROPOSED, SKIPPED, Dataset, Label, RobotLabel

TOOL_SOURCE = "tool"
TOOL_NAME = f"robocal-label/{robocal.__version__}"
UNLABELLED = "unlabelled"
# What a person decided; "proposed" (a detector's guess) and no label at all still need them.
DECIDED = (LABELLED, NO_ROBOT, SKIPPED)
# A cloud beyond this many points is shown decimated (the geometry always uses all of them).
# HoloLens 1 long-throw frames (448 x 450 = 201,600 pixels) stay whole.
DEFAULT_MAX_DISPLAY_POINTS = 400_000


class UnknownFrame(KeyError):
    """A frame id that is not in the dataset."""


@dataclass
class Cloud:
    points: np.ndarray  # (N,3) float32, world frame, finite
    T_world_camera: np.ndarray  # (4,4)
    t: float
    sequence: str


class LabelStore:
    def __init__(self, root: str | os.PathLike, cfg: GeometryConfig = DEFAULT_CONFIG,
                 max_display_points: int = DEFAULT_MAX_DISPLAY_POINTS,
                 cache_frames: int = 6) -> None:
        self.ds = Dataset(root)
        self.root = Path(root)
        self.cfg = cfg
        self.max_display_points = max_display_points
        profile = self.ds.profile
        self.center_base = profile.box_center_base
        # Base x is the longer side for a robot longer than wide (the profile says which).
        self.length_is_longer = bool(profile.box_size[0] >= profile.box_size[1])
        self._cache: OrderedDict[str, Cloud] = OrderedDict()
        self._cache_frames = cache_frames
        self._lock = threading.Lock()
        self._load_lock = threading.Lock()
        self._known = set(self.ds.ids)
        self._statuses: dict[str, str] | None = None

    # -- frames ---------------------------------------------------------------------------------

    @property
    def ids(self) -> list[str]:
        return self.ds.ids

    def check(self, fid: str) -> str:
        """fid if it names a frame (re-listing once: a recorder may be adding frames)."""
        if fid not in self._known:
            self.refresh()
            if fid not in self._known:
                raise UnknownFrame(fid)
        return fid

    def refresh(self) -> None:
        with self._lock:
            self.ds.refresh()
            self._known = set(self.ds.ids)

    def cloud(self, fid: str) -> Cloud:
        """The frame's cloud in the world frame (a few recent frames are kept)."""
        self.check(fid)
        with self._lock:
            hit = self._cache.get(fid)
            if hit is not None:
                self._cache.move_to_end(fid)
                return hit
        # One loader at a time: the page asks for a frame's details and its points at once,
        # and the second request should find the first one's cloud rather than redo it.
        with self._load_lock:
            with self._lock:
                hit = self._cache.get(fid)
            return hit if hit is not None else self._load(fid)

    def _load(self, fid: str) -> Cloud:
        frame = self.ds.frame(fid)
        pts = transform_points(frame.T_world_camera.astype(np.float32),
                               frame.camera_points(self.ds.sensor).astype(np.float32))
        pts = np.ascontiguousarray(pts[np.isfinite(pts).all(axis=1)], dtype=np.float32)
        cloud = Cloud(pts, frame.T_world_camera, frame.t, frame.sequence)
        with self._lock:
            self._cache[fid] = cloud
            while len(self._cache) > self._cache_frames:
                self._cache.popitem(last=False)
        return cloud

    def display_points(self, fid: str) -> tuple[np.ndarray, int]:
        """-> (the points to show, float32 (M,3); the cloud's full count). Decimated, with a
        fixed seed (the same frame always shows the same points), only past the limit."""
        pts = self.cloud(fid).points
        if len(pts) <= self.max_display_points:
            return pts, len(pts)
        keep = np.random.default_rng(0).choice(len(pts), self.max_display_points,
                                               replace=False)
        return np.ascontiguousarray(pts[np.sort(keep)]), len(pts)

    # -- labels ---------------------------------------------------------------------------------

    def label(self, fid: str) -> Label | None:
        return self.ds.label(self.check(fid))

    def status(self, fid: str) -> str:
        label = self.ds.label(fid)
        return label.status if label is not None else UNLABELLED

    def statuses(self) -> list[tuple[str, str]]:
        """Every frame's status, read from the label files (new frames included)."""
        self.refresh()
        out = [(fid, self.status(fid)) for fid in self.ids]
        self._statuses = dict(out)
        return out

    def cached_statuses(self) -> list[tuple[str, str]]:
        """The statuses as last read, updated by this store's writes: counting after each
        key press must not re-read thousands of label files."""
        if self._statuses is None:
            return self.statuses()
        return list(self._statuses.items())

    @staticmethod
    def counts(statuses: Sequence[tuple[str, str]]) -> dict[str, int]:
        out = {s: 0 for s in (LABELLED, NO_ROBOT, SKIPPED, PROPOSED, UNLABELLED)}
        for _, s in statuses:
            out[s] = out.get(s, 0) + 1
        out["total"] = len(statuses)
        out["done"] = out[LABELLED] + out[NO_ROBOT]  # what training can use
        return out

    def write(self, fid: str, status: str, robots: Sequence[RobotLabel] = (),
              extra: dict[str, Any] | None = None) -> Label:
        """A person's decision -> the frame's label file (atomically).

        What the old label carried that the tool does not decide (a synthetic label's truth,
        scene, visible points) is kept; a detector's proposal it replaces is kept as
        ``proposal`` (its score), so that how often proposals were accepted can be counted.
        """
        self.check(fid)
        if status not in DECIDED:
            raise ValueError(f"the tool writes {DECIDED}, not {status!r}")
        if status == LABELLED and not robots:
            raise ValueError("a 'labelled' label needs at least one robot")
        if status != LABELLED and robots:
            raise ValueError(f"a {status!r} label has no robots")
        old = self.ds.label(fid)
        kept: dict[str, Any] = {}
        if old is not None:
            kept = {k: v for k, v in old.extra.items() if k not in ("score", "detections")}
            if old.status == PROPOSED:
                kept["proposal"] = {"source": old.source, "score": old.extra.get("score"),
                                    "robots": len(old.robots)}
        kept.update(extra or {})
        kept["tool"] = TOOL_NAME
        kept["labelled_at"] = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
        label = Label(status=status, robots=list(robots), source=TOOL_SOURCE, extra=kept)
        self.ds.write_label(fid, label)
        if self._statuses is not None:
            self._statuses[fid] = status
        return label

    # -- the 3-click box ------------------------------------------------------------------------

    def box(self, fid: str, corners: Sequence[Sequence[float]],
            front: Sequence[float] | None = None) -> CornerBox:
        """The box of 3 clicked corners on this frame's cloud; the front faces ``front`` if
        given, else the headset that took the frame."""
        cloud = self.cloud(fid)
        return box_from_corners(cloud.points, corners, self.ds.world_up, front=front,
                                viewpoint=cloud.T_world_camera[:3, 3],
                                center_base=self.center_base,
                                length_is_longer=self.length_is_longer, cfg=self.cfg)

    def label_from_corners(self, fid: str, corners: Sequence[Sequence[float]],
                           front: Sequence[float] | None = None, flip: bool = False,
                           dry_run: bool = False
                           ) -> tuple[CornerBox, RobotLabel, Label | None]:
        """The headless path: 3 corners -> the box -> a 'labelled' label (none if dry_run).

        flip turns the front round (the tool's f key). -> (the geometry, the robot as
        labelled, the label written).
        """
        b = self.box(fid, corners, front)
        T, size = (turn_box(b.T_world_base, b.size, b.center, 2) if flip
                   else (b.T_world_base, b.size))
        robot = RobotLabel(T, size, b.center)
        if dry_run:
            return b, robot, None
        extra = {"corners": np.asarray(corners, dtype=float).tolist(), "flipped": flip,
                 "box_points": b.n_points}
        return b, robot, self.write(fid, LABELLED, [robot], extra)
