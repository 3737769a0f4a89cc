"""What a simulated headset sends, and the truth it keeps to score the answers.

A frame source (live renderer or dataset replay) yields ``SimFrame``s in order; the session
client (client_sim/client.py) sends them and pairs each answer with the frame's ``Truth``.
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
class SimFrame:
    index: int  # position in the source
    t: float  # capture time, sensor clock (s)
    T_world_camera: np.ndarray  # (4,4) what the headset's tracking reports
    T_map_base: np.ndarray | None  # (4,4) what the robot's localisation gives for time t
    depth: np.ndarray | None = None  # (H,W) uint16
    points: np.ndarray | None = None  # (N,3) float32, camera frame (recorded point clouds)
    truth: Truth | None = None  # None: a recording without ground truth
    sequence: str = ""  # a new sequence is a new headset session: the calibration restarts


class FrameSource(Protocol):
    """Frames in order. ``next`` blocks until the next frame is ready; None once finished."""

    sensor: Sensor
    world_up: tuple[float, float, float]
    rate_hz: float  # the source's own frame rate (the sensor's)
    n_frames: int
    description: str

    def start(self) -> None: ...

    def wait_buffered(self, n: int, timeout: float | None = None) -> int:
        """Block until ``n`` frames are ready (or the source ends); how many are ready."""
        ...

    def next(self, timeout: float | None = None) -> SimFrame | None: ...

    def close(self) -> None: ...
