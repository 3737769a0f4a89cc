"""Depth sensors: the pixel-ray lookup table (LUT), presets, and depth -> points.

A LUT maps pixel (row, col) to the point where its ray meets the camera's unit plane,
``(x/z, y/z)`` in the OpenCV camera frame (ROBOT.md), like HoloLens Research Mode's
``MapImagePointToCameraUnitPlane``. A pixel whose ray is unknown carries NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

DepthKind = Literal["radial", "planar"]


def lut_from_intrinsics(
    width: int, height: int, fx: float, fy: float, cx: float, cy: float, k1: float = 0.0,
    k2: float = 0.0,
) -> np.ndarray:
    """Pinhole (optionally radially distorted) camera -> LUT (H, W, 2) float32.

    Pixel centres sit at integer coordinates (OpenCV). With k1/k2 the pixel's normalised
    coordinates are *distorted* ones, and the LUT holds the undistorted ray: for a distorted
    radius r_d the ray's radius is r_u = r_d * (1 + k1 r_d^2 + k2 r_d^4). That is the shape of
    a wide-angle ToF lens, and why a renderer must sample per ray rather than assume a pinhole.
    """
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float64),
                             np.arange(height, dtype=np.float64))
    xd = (cols - cx) / fx
    yd = (rows - cy) / fy
    r2 = xd * xd + yd * yd
    scale = 1.0 + k1 * r2 + k2 * r2 * r2
    return np.stack([xd * scale, yd * scale], axis=-1).astype(np.float32)


# Nominal lens models of the presets. They are approximations of the devices (field of view,
# resolution, a barrel-type distortion) so that synthetic data looks like theirs; a real app
# should send its device's own LUT (hl2ss / Research Mode give it), which always wins.
PRESETS: dict[str, dict] = {
    "hl2_longthrow": dict(width=320, height=288, fx=208.0, fy=208.0, k1=0.08, rate_hz=5.0,
                          min_m=0.4, max_m=4.0, max_return_m=7.5),
    "hl2_ahat": dict(width=512, height=512, fx=217.0, fy=217.0, k1=0.10, rate_hz=45.0,
                     min_m=0.1, max_m=1.0, max_return_m=1.055),
    "hl1_longthrow": dict(width=448, height=450, fx=230.0, fy=230.0, k1=0.08, rate_hz=5.0,
                          min_m=0.4, max_m=4.0, max_return_m=7.5),
}


@dataclass
class Sensor:
    """What a client's ``Sensor`` message carries (PROTOCOL.md), with the LUT resolved."""

    width: int
    height: int
    lut: np.ndarray  # (H, W, 2) float32
    depth_unit_m: float = 0.001
    depth_kind: DepthKind = "radial"
    min_m: float = 0.4
    max_m: float = 4.0
    preset: str | None = None
    rate_hz: float = 5.0
    # Farthest distance at which the simulated sensor still returns a value; beyond it a
    # pixel reads 0 ("no return"). Only the synthetic renderer uses it.
    max_return_m: float = 7.5
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.lut = np.asarray(self.lut, dtype=np.float32)
        if self.lut.shape != (self.height, self.width, 2):
            raise ValueError(
                f"LUT shape {self.lut.shape} does not match {self.height}x{self.width}x2"
            )
        if self.depth_kind not in ("radial", "planar"):
            raise ValueError(f"depth_kind must be 'radial' or 'planar', got {self.depth_kind!r}")
        if not (0 < self.min_m < self.max_m):
            raise ValueError(f"need 0 < min_m < max_m, got {self.min_m}, {self.max_m}")
        if not self.depth_unit_m > 0:
            raise ValueError("depth_unit_m must be positive")

    @classmethod
    def from_preset(cls, name: str) -> Sensor:
        if name not in PRESETS:
            raise ValueError(f"unknown sensor preset {name!r}; known: {sorted(PRESETS)}")
        p = PRESETS[name]
        w, h = p["width"], p["height"]
        lut = lut_from_intrinsics(w, h, p["fx"], p["fy"], (w - 1) / 2, (h - 1) / 2, p["k1"])
        return cls(width=w, height=h, lut=lut, depth_kind="radial", min_m=p["min_m"],
                   max_m=p["max_m"], preset=name, rate_hz=p["rate_hz"],
                   max_return_m=p["max_return_m"])

    @classmethod
    def from_intrinsics(cls, width: int, height: int, fx: float, fy: float, cx: float,
                        cy: float, **kw) -> Sensor:
        return cls(width=width, height=height,
                   lut=lut_from_intrinsics(width, height, fx, fy, cx, cy), **kw)

    def to_meta(self) -> dict:
        """JSON-able description; the LUT itself is stored beside it (see dataset.py)."""
        return dict(width=self.width, height=self.height, depth_unit_m=self.depth_unit_m,
                    depth_kind=self.depth_kind, min_m=self.min_m, max_m=self.max_m,
                    preset=self.preset, rate_hz=self.rate_hz, max_return_m=self.max_return_m)

    @classmethod
    def from_meta(cls, meta: dict, lut: np.ndarray) -> Sensor:
        keys = ("width", "height", "depth_unit_m", "depth_kind", "min_m", "max_m", "preset",
                "rate_hz", "max_return_m")
        return cls(lut=lut, **{k: meta[k] for k in keys if k in meta})

    def points(self, depth: np.ndarray) -> np.ndarray:
        """Depth frame (H, W) -> (N, 3) float32 camera-frame points; see depth_to_points."""
        return depth_to_points(depth, self.lut, depth_unit_m=self.depth_unit_m,
                               depth_kind=self.depth_kind, min_m=self.min_m, max_m=self.max_m)


def depth_to_points(
    depth: np.ndarray,
    lut: np.ndarray,
    *,
    depth_unit_m: float = 0.001,
    depth_kind: DepthKind = "radial",
    min_m: float = 0.4,
    max_m: float = 4.0,
) -> np.ndarray:
    """Depth (H, W) in ``depth_unit_m`` units -> (N, 3) float32 points in the camera frame.

    Zeros (no measurement), values outside [min_m, max_m] (compared in metres on the value as
    measured: along the ray for radial depth, along z for planar) and pixels whose LUT entry is
    NaN are dropped. Points come in row-major pixel order. Radial: Z = D / sqrt(u^2 + v^2 + 1).
    """
    if depth.ndim != 2 or depth.shape != lut.shape[:2] or lut.shape[2] != 2:
        raise ValueError(f"depth {depth.shape} and LUT {lut.shape} do not match (H, W) / (H, W, 2)")
    d = depth.astype(np.float32) * np.float32(depth_unit_m)
    valid = (depth > 0) & (d >= min_m) & (d <= max_m) & np.isfinite(lut).all(axis=-1)
    d = d[valid]
    uv = lut[valid]
    if depth_kind == "radial":
        z = d / np.sqrt(uv[:, 0] ** 2 + uv[:, 1] ** 2 + 1.0)
    elif depth_kind == "planar":
        z = d
    else:
        raise ValueError(f"depth_kind must be 'radial' or 'planar', got {depth_kind!r}")
    return np.stack([uv[:, 0] * z, uv[:, 1] * z, z], axis=-1).astype(np.float32)
