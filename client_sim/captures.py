"""What a simulated headset captures, and the truth it keeps to score the answers.

A ``Capture`` is one depth image (or point cloud) with the poses of its instant: what goes
out as one protocol ``frame`` message. (It is called a capture, not a frame, because
"frame" already means the wire message, a dataset's stored frame and a coordinate frame.)
A ``CaptureSource`` (live renderer or dataset replay) yields captures in order; the session
client (client_sim/client.py) sends them and pairs each answer with the capture's ``Truth``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from robocal.geometry.sensors import Sensor


@dataclass(frozen=True)
class Truth:
    T_map_world: np.ndarray  # (4,4) the calibration the server should find
    T_map_base: np.ndarray  # (4,4) where the robot really is at the frame's time

    @property
    def robot_in_map(self) -> np.ndarray:
        """The robot's base origin (the floor under it), map frame."""
        return self.T_map_base[:3, 3]


@dataclass(frozen=True)
class Capture:
    index: int  # position in the source
    t: float  # capture time, sensor clock (s)
    T_world_camera: np.ndarray  # (4,4) what the headset's tracking reports
    T_map_base: np.ndarray | None  # (4,4) what the robot's localisation gives for time t
    depth: np.ndarray | None = None  # (H,W) uint16
    points: np.ndarray | None = None  # (N,3) float32, camera frame (recorded point clouds)
    truth: Truth | None = None  # None: a recording without ground truth
    sequence: str = ""  # a new sequence is a new headset session: the calibration restarts
    joints: dict[str, float] | None = None  # the robot's joint positions, where known


class CaptureSource(Protocol):
    """Captures in order. ``next`` blocks until the next frame is ready; None once finished."""

    sensor: Sensor
    world_up: tuple[float, float, float]
    rate_hz: float  # the source's own frame rate (the sensor's)
    n_frames: int
    description: str

    def start(self) -> None: ...

    def wait_buffered(self, n: int, timeout: float | None = None) -> int:
        """Block until ``n`` frames are ready (or the source ends); how many are ready."""
        ...

    def next(self, timeout: float | None = None) -> Capture | None: ...

    def close(self) -> None: ...
