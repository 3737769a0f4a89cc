"""Wire protocol v1 (PROTOCOL.md): every message as a pydantic model, the error codes.

Models ignore unknown fields (the protocol says both sides do). Client messages are validated
from MessagePack (bytes stay bytes) or from JSON (where ``Array.data`` is base64: models that
carry arrays decode it through ``val_json_bytes``). Transforms stay plain lists of 16 numbers
here; server/prep.py checks that they are proper rigid transforms.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, ValidationError

PROTOCOL_VERSION = 1

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Transform = Annotated[list[float], Field(min_length=16, max_length=16,
                                         description="4x4 rigid transform, row-major")]


class ErrorCode(StrEnum):
    bad_hello = "bad_hello"
    bad_frame = "bad_frame"
    unauthorized = "unauthorized"
    too_large = "too_large"
    overloaded = "overloaded"
    not_ready = "not_ready"
    internal = "internal"
    not_found = "not_found"     # added to v1 (HTTP only): GET /v1/sessions/{id}/calibration


HTTP_STATUS: dict[ErrorCode, int] = {
    ErrorCode.bad_hello: 400,
    ErrorCode.bad_frame: 400,
    ErrorCode.unauthorized: 401,
    ErrorCode.too_large: 413,
    ErrorCode.overloaded: 503,
    ErrorCode.not_ready: 503,
    ErrorCode.internal: 500,
    ErrorCode.not_found: 404,
}


class ProtocolError(Exception):
    """A failure the client is told about: an ``error`` message, or an HTTP error body."""

    def __init__(self, code: ErrorCode, message: str, seq: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.seq = seq

    @property
    def http_status(self) -> int:
        return HTTP_STATUS[self.code]


def describe_validation_error(e: ValidationError, limit: int = 3) -> str:
    """A short, client-readable summary of a pydantic error (never the input values)."""
    parts = []
    for err in e.errors(include_input=False)[:limit]:
        loc = ".".join(str(x) for x in err["loc"]) or "message"
        parts.append(f"{loc}: {err['msg']}")
    more = len(e.errors()) - limit
    return "; ".join(parts) + (f" (+{more} more)" if more > 0 else "")


class _Message(BaseModel):
    # JSON bodies carry bytes as base64 (PROTOCOL.md); MessagePack carries them as bin.
    model_config = ConfigDict(extra="ignore", val_json_bytes="base64", ser_json_bytes="base64")


# Building blocks -----------------------------------------------------------------------------


class Array(_Message):
    """An n-d array: little-endian, C order, compressed by ``codec``."""

    dtype: Literal["uint16", "float32", "float16"]
    shape: list[Annotated[int, Field(ge=0)]]
    codec: str = Field(description="raw | zstd | png | lz4 (see GET /v1/info for the list)")
    data: bytes = Field(description="the encoded bytes; base64 in JSON")


class Intrinsics(_Message):
    # Finite: an infinite focal length or centre would turn every ray into NaN.
    fx: FiniteFloat = Field(gt=0)
    fy: FiniteFloat = Field(gt=0)
    cx: FiniteFloat
    cy: FiniteFloat


class Sensor(_Message):
    """The protocol's ``Sensor``: a preset, a LUT, or pinhole intrinsics.

    With a preset, fields left out take the preset's values (not the defaults below), so
    ``{"preset": "hl2_ahat"}`` gets AHAT's range; fields given override the preset's.
    """

    preset: Literal["hl2_longthrow", "hl2_ahat", "hl1_longthrow"] | None = None
    width: int | None = Field(None, ge=1)
    height: int | None = Field(None, ge=1)
    # Finite: an infinite max_m lets infinite depths (any value times an infinite or huge
    # depth_unit_m) through as points, and NaN into the detector.
    depth_unit_m: FiniteFloat = Field(0.001, gt=0)
    depth_kind: Literal["radial", "planar"] = "radial"
    min_m: FiniteFloat = Field(0.4, gt=0)
    max_m: FiniteFloat = Field(4.0, gt=0)
    lut: Array | None = Field(None, description="float32 H x W x 2: (x/z, y/z) per pixel")
    intrinsics: Intrinsics | None = None


class Fit(_Message):
    rmse_m: float = Field(description="residual of the observed points on the posed model")
    inlier_frac: float = Field(description="share of the observed points in the robot's box "
                                           "that lie on the model")
    coverage: float = Field(description="share of the model's visible surface observed")


class Detection(_Message):
    score: float = Field(description="0 to 1, the detector's")
    center: Vec3 = Field(description="box centre, world frame")
    size: Vec3 = Field(description="full sizes along base x, base y, up (m)")
    T_world_base: Transform
    verified: bool = Field(False, description="the robot's geometric model, placed at "
                                              "T_world_base, explains the observed points")
    fit: Fit | None = None


class Fused(_Message):
    T_map_world: Transform | None = Field(None, description="absent while searching")
    status: Literal["searching", "converging", "locked"] = "searching"
    frames: int = Field(description="frames in the fusion (verified, with T_map_base)")
    inliers: int
    sigma_t_m: float = Field(description="one-sigma translation uncertainty at the robot's "
                                         "latest position")
    sigma_yaw_deg: float = Field(description="one-sigma yaw uncertainty")


class FrameCalibration(_Message):
    T_map_world: Transform = Field(description="T_map_base @ inv(T_world_base), this frame")


class Calibration(_Message):
    frame: FrameCalibration | None = Field(
        None, description="absent when this frame has no usable detection")
    fused: Fused | None = Field(None, description="absent until a frame has contributed")


class Timing(_Message):
    queue_ms: float
    decode_ms: float
    detect_ms: float
    total_ms: float
    verify_ms: float = Field(0.0, description="refinement and verification (in total_ms)")


class ModelInfo(_Message):
    name: str
    robot: str
    checkpoint: str


class Limits(_Message):
    max_message_bytes: int
    max_points: int


# Client -> server ------------------------------------------------------------------------------


class Hello(_Message):
    type: Literal["hello"] = "hello"
    protocol: int
    client: str = ""
    sensor: Sensor | None = None
    world_up: Vec3 = [0.0, 1.0, 0.0]
    token: str | None = None


class Frame(_Message):
    type: Literal["frame"] = "frame"
    seq: int
    # Finite: the result echoes t, and a JSON answer cannot carry NaN or infinity.
    t: FiniteFloat = Field(description="seconds, sensor clock")
    depth: Array | None = Field(None, description="uint16 H x W, needs hello's sensor")
    points: Array | None = Field(None, description="float32 N x 3, camera frame")
    T_world_camera: Transform
    T_map_base: Transform | None = None
    joints: dict[str, float] | None = Field(
        None, description="the robot's joint positions at t, keyed by URDF joint names")


class Reset(_Message):
    type: Literal["reset"] = "reset"


class Bye(_Message):
    type: Literal["bye"] = "bye"


class PredictRequest(_Message):
    """POST /v1/predict: a frame's fields plus ``sensor`` and ``world_up``.

    Without ``T_world_camera`` the world is the camera frame and ``world_up`` defaults to
    ``[0, -1, 0]`` (OpenCV's y points down); with it, ``world_up`` defaults to ``[0, 1, 0]``.
    """

    model_config = ConfigDict(title="PredictRequest")

    seq: int = 0
    t: FiniteFloat = 0.0  # echoed in the result: JSON has no NaN or infinity
    depth: Array | None = None
    points: Array | None = None
    T_world_camera: Transform | None = None
    T_map_base: Transform | None = None
    joints: dict[str, float] | None = None
    sensor: Sensor | None = None
    world_up: Vec3 | None = None


# Server -> client ------------------------------------------------------------------------------


class Welcome(_Message):
    type: Literal["welcome"] = "welcome"
    protocol: int = PROTOCOL_VERSION
    session: str
    server: str
    model: ModelInfo
    limits: Limits


class Result(_Message):
    type: Literal["result"] = "result"
    seq: int
    t: float
    detections: list[Detection] = Field(description="best first; may be empty")
    calibration: Calibration | None = Field(None, description="only when T_map_base is given")
    timing: Timing
    dropped: int = Field(0, description="frames of this session replaced since the last result")


class Error(_Message):
    type: Literal["error"] = "error"
    code: ErrorCode
    message: str
    seq: int | None = None


class HttpError(_Message):
    code: ErrorCode
    message: str


class Info(_Message):
    server: str
    version: str
    protocol: int
    model: ModelInfo | None = Field(None, description="absent until the model is loaded")
    robot: dict[str, Any] | None = Field(None, description="the model's robot profile")
    limits: Limits
    codecs: list[str]
    sensor_presets: list[str]
    ready: bool


def dump(msg: BaseModel) -> dict[str, Any]:
    """A server message -> the plain map that goes on the wire (None fields dropped)."""
    return msg.model_dump(mode="python", exclude_none=True)
