"""Replayed frames: a dataset directory (model/dataset.py), frame by frame in id order.

Each frame carries what was recorded (depth or points, T_world_camera, T_map_base) and, where
its label holds one (synthetic data), the truth: ``extra["truth"]`` with T_map_world and the
robot's true T_map_base. A dataset of several sequences is several headset sessions, each
with its own world anchor: the client resets the calibration where the sequence changes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robocal.client_sim.captures import Capture, Truth
from robocal.model.dataset import Dataset


def truth_of(extra: dict) -> Truth | None:
    t = extra.get("truth") if extra else None
    if not t or "T_map_world" not in t or "T_map_base" not in t:
        return None
    return Truth(np.asarray(t["T_map_world"], dtype=np.float64).reshape(4, 4),
                 np.asarray(t["T_map_base"], dtype=np.float64).reshape(4, 4))


class DatasetReplay:
    """A CaptureSource over a dataset directory (frames are read as they are asked for)."""

    def __init__(self, root: str | Path, limit: int | None = None,
                 send_joints: bool = False) -> None:
        self.ds = Dataset(root)
        self.send_joints = send_joints  # the recorded arm joints go out as frame.joints
        self.sensor = self.ds.sensor
        self.world_up = tuple(float(x) for x in self.ds.world_up)
        self.rate_hz = float(self.sensor.rate_hz)
        self.n_frames = len(self.ds) if limit is None else min(limit, len(self.ds))
        self.description = f"replay of {root} ({self.n_frames} frames)"
        self._next = 0

    def start(self) -> None:
        pass

    def wait_buffered(self, n: int, timeout: float | None = None) -> int:
        return self.n_frames - self._next  # read on demand: always ready

    def frame(self, i: int) -> Capture:
        f = self.ds.frame(i)
        label = self.ds.label(f.id)
        return Capture(index=i, t=f.t, T_world_camera=f.T_world_camera,
                        T_map_base=f.T_map_base, depth=f.depth, points=f.points,
                        truth=truth_of(label.extra) if label is not None else None,
                        sequence=f.sequence,
                        joints=label.extra.get("joints") if self.send_joints and label else None)

    def next(self, timeout: float | None = None) -> Capture | None:
        if self._next >= self.n_frames:
            return None
        self._next += 1
        return self.frame(self._next - 1)

    def close(self) -> None:
        pass
