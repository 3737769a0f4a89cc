"""Frame preparation: validated protocol messages -> the upright cloud the detector takes.

Two steps. ``check_frame`` runs as a message arrives, on the event loop: poses, shapes,
codec, counts, everything that costs microseconds, so a bad frame is told at once; it gives a
``CheckedInput``. ``decode_frame`` is the CPU-bound part (decompression, depth -> points, one
matrix product over the cloud) and gives an ``UprightCloud``; the inference worker has it run
in the decode pool just before the frame's turn, so frames that a newer one replaces are never
decoded. Every failure is a ProtocolError with the protocol's code: a bad message costs its
sender an ``error``, nothing more.

Names: ``FrameMessage`` is the protocol's ``frame`` message (robocal.wire.protocol.Frame);
the server's own stages of it are ``CheckedInput`` and ``UprightCloud``, so that "frame" keeps
meaning the message (and, in the recorder, the dataset's frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robocal.geometry.sensors import PRESETS, Sensor, lut_from_intrinsics
from robocal.geometry.transforms import T_from_list, TransformError, inv_T, transform_points
from robocal.geometry.upright import CAMERA_WORLD_UP, HOLOLENS_WORLD_UP, T_world_upright, unit_up
from robocal.wire.codecs import CODECS, DTYPES, CodecError, decode_array
from robocal.wire.protocol import Array, ErrorCode, PredictRequest, ProtocolError
from robocal.wire.protocol import Frame as FrameMessage
from robocal.wire.protocol import Sensor as SensorMsg


@dataclass(frozen=True)
class PrepLimits:
    max_points: int
    max_array_bytes: int  # decoded size of one array (depth, points or LUT)


@dataclass
class UprightCloud:
    """A decoded frame ready for the model (its cloud in the upright frame), with what the
    answer needs to go back to the world."""

    seq: int
    t: float
    points_upright: np.ndarray  # (N,3) float32, finite; N may be 0 (nothing in range)
    T_world_upright: np.ndarray  # (4,4)
    T_map_base: np.ndarray | None  # (4,4)
    world_up: np.ndarray  # (3,) unit
    joints: dict[str, float] | None = None  # the frame's joint positions, if sent


def _bad_frame(message: str, seq: int | None) -> ProtocolError:
    return ProtocolError(ErrorCode.bad_frame, message, seq)


def resolve_world_up(world_up: list[float] | None, default: tuple[float, float, float]
                     ) -> np.ndarray:
    """-> unit (3,) vector; raises ValueError for a zero or non-finite one."""
    return unit_up(default if world_up is None else world_up)


def resolve_sensor(spec: SensorMsg, limits: PrepLimits) -> Sensor:
    """The protocol's Sensor -> robocal.geometry.sensors.Sensor with its LUT; raises ValueError."""
    given = spec.model_fields_set
    if spec.preset is not None:
        sensor = Sensor.from_preset(spec.preset)
        # Fields the client gave override the preset's; the rest keep the preset's values.
        for name in ("depth_unit_m", "depth_kind", "min_m", "max_m"):
            if name in given:
                setattr(sensor, name, getattr(spec, name))
        if ("width" in given and spec.width != sensor.width) or (
                "height" in given and spec.height != sensor.height):
            p = PRESETS[spec.preset]
            raise ValueError(f"preset {spec.preset} is {p['width']} x {p['height']}")
        if spec.lut is not None or spec.intrinsics is not None:
            raise ValueError("give a preset, a lut or intrinsics, not several")
        sensor.__post_init__()  # re-check the overridden range
    else:
        if spec.width is None or spec.height is None:
            raise ValueError("sensor needs width and height (or a preset)")
        if spec.width * spec.height > limits.max_points:
            raise ValueError(f"a {spec.width} x {spec.height} sensor exceeds max_points "
                             f"{limits.max_points}")
        w, h = spec.width, spec.height
        if (spec.lut is None) == (spec.intrinsics is None):
            raise ValueError("sensor needs exactly one of lut, intrinsics or preset")
        if spec.lut is not None:
            if spec.lut.dtype != "float32" or list(spec.lut.shape) != [h, w, 2]:
                raise ValueError(f"lut must be float32 {h} x {w} x 2, got {spec.lut.dtype} "
                                 f"{spec.lut.shape}")
            try:
                lut = decode_array(spec.lut.dtype, spec.lut.shape, spec.lut.codec,
                                   spec.lut.data, limits.max_array_bytes)
            except CodecError as e:
                raise ValueError(f"lut: {e}") from e
        else:
            k = spec.intrinsics
            lut = lut_from_intrinsics(w, h, k.fx, k.fy, k.cx, k.cy)
        sensor = Sensor(width=w, height=h, lut=np.array(lut, dtype=np.float32),
                        depth_unit_m=spec.depth_unit_m, depth_kind=spec.depth_kind,
                        min_m=spec.min_m, max_m=spec.max_m)
    if sensor.width * sensor.height > limits.max_points:
        raise ValueError(f"a {sensor.width} x {sensor.height} sensor exceeds max_points "
                         f"{limits.max_points}")
    return sensor


def _decode(a: Array, what: str, limits: PrepLimits, seq: int) -> np.ndarray:
    try:
        return decode_array(a.dtype, a.shape, a.codec, a.data, limits.max_array_bytes)
    except CodecError as e:
        raise _bad_frame(f"{what}: {e}", seq) from e


def _transform(values: list[float] | None, what: str, seq: int) -> np.ndarray | None:
    if values is None:
        return None
    try:
        return T_from_list(values)
    except TransformError as e:
        raise _bad_frame(f"{what}: {e}", seq) from e


@dataclass
class CheckedInput:
    """A frame message (or /v1/predict request) whose cheap checks passed (poses, shapes,
    codec, counts), not yet decoded."""

    msg: FrameMessage | PredictRequest
    sensor: Sensor | None
    world_up: np.ndarray  # (3,) unit
    T_world_camera: np.ndarray  # (4,4); the identity for a predict without one
    T_map_base: np.ndarray | None
    joints: dict[str, float] | None = None


def _check_array(a: Array, what: str, seq: int) -> None:
    """What can be checked without decoding: the codec exists and carries the dtype, and a raw
    array's byte count matches its shape."""
    codec = CODECS.get(a.codec)
    if codec is None:
        raise _bad_frame(f"{what}: unknown codec {a.codec!r}; known: {sorted(CODECS)}", seq)
    if codec.dtypes is not None and a.dtype not in codec.dtypes:
        raise _bad_frame(f"{what}: codec {a.codec} carries {sorted(codec.dtypes)}, "
                         f"not {a.dtype}", seq)
    if a.codec == "raw" and len(a.data) != math.prod(a.shape) * DTYPES[a.dtype].itemsize:
        raise _bad_frame(f"{what}: {len(a.data)} bytes of data do not fit {a.dtype} "
                         f"{a.shape}", seq)


def check_frame(frame: FrameMessage | PredictRequest, sensor: Sensor | None,
                world_up: np.ndarray, limits: PrepLimits) -> CheckedInput:
    """Every check that costs microseconds, run as the message arrives (on the event loop),
    so that a bad frame is told at once even when a newer frame would replace it."""
    seq = frame.seq
    T_world_camera = _transform(frame.T_world_camera, "T_world_camera", seq)
    T_map_base = _transform(frame.T_map_base, "T_map_base", seq)
    if (frame.depth is None) == (frame.points is None):
        raise _bad_frame("a frame carries exactly one of depth or points", seq)
    if frame.depth is not None:
        if sensor is None:
            raise _bad_frame("a depth frame needs a sensor (in hello, or in the request)", seq)
        d = frame.depth
        if d.dtype != "uint16" or list(d.shape) != [sensor.height, sensor.width]:
            raise _bad_frame(f"depth must be uint16 {sensor.height} x {sensor.width} (the "
                             f"sensor's), got {d.dtype} {d.shape}", seq)
        _check_array(d, "depth", seq)
    else:
        p = frame.points
        if p.dtype not in ("float32", "float16") or len(p.shape) != 2 or p.shape[1] != 3:
            raise _bad_frame(f"points must be float32 N x 3, got {p.dtype} {p.shape}", seq)
        if p.shape[0] > limits.max_points:
            raise _bad_frame(f"{p.shape[0]} points exceed max_points {limits.max_points}", seq)
        if p.shape[0] == 0:
            raise _bad_frame("empty cloud: no points", seq)
        _check_array(p, "points", seq)
    return CheckedInput(msg=frame, sensor=sensor, world_up=world_up,
                        T_world_camera=np.eye(4) if T_world_camera is None else T_world_camera,
                        T_map_base=T_map_base, joints=_check_joints(frame.joints, seq))


def _check_joints(joints: dict[str, float] | None, seq: int) -> dict[str, float] | None:
    if joints is not None and not all(np.isfinite(v) for v in joints.values()):
        raise _bad_frame("joints: every position must be finite", seq)
    return joints


def check_request(req: PredictRequest, limits: PrepLimits) -> CheckedInput:
    """A /v1/predict request's sensor (if any) and its frame's checks, as a stream session's.

    Resolving a sensor may decode a whole LUT: run it in the decode pool.
    """
    sensor = None
    if req.sensor is not None:
        try:
            sensor = resolve_sensor(req.sensor, limits)
        except ValueError as e:
            raise _bad_frame(f"sensor: {e}", req.seq) from e
    return check_frame(req, sensor, predict_world_up(req), limits)


def camera_points(checked: CheckedInput, limits: PrepLimits) -> np.ndarray:
    """The frame's depth or points -> (N,3) float32 camera-frame points, all finite."""
    frame, sensor, seq = checked.msg, checked.sensor, checked.msg.seq
    if frame.depth is not None:
        depth = _decode(frame.depth, "depth", limits, seq)
        # No valid pixel (all out of range) is a measurement, not an error: no robot in it.
        return sensor.points(depth)
    pts = _decode(frame.points, "points", limits, seq).astype(np.float32)
    # Invalid pixels sent as NaN (some hl2ss paths do) are dropped, not an error.
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        raise _bad_frame("empty cloud: no finite points", seq)
    return pts


def decode_frame(checked: CheckedInput, limits: PrepLimits) -> UprightCloud:
    """Decode a checked frame; the cloud comes back in the upright frame. CPU-bound: runs in
    the decode pool, and only for frames that will run (not for frames a newer one replaces).
    """
    pts_camera = camera_points(checked, limits)
    T_wu = T_world_upright(checked.T_world_camera, checked.world_up)
    T_upright_camera = inv_T(T_wu) @ checked.T_world_camera
    # Finite but huge float32 coordinates (~1e38) can overflow to inf in the rotation; like
    # NaN pixels they are no measurement (a real cloud loses nothing here), dropped below.
    with np.errstate(over="ignore", invalid="ignore"):
        pts_u = transform_points(T_upright_camera, pts_camera).astype(np.float32, copy=False)
    finite = np.isfinite(pts_u).all(axis=1)
    if not finite.all():
        pts_u = pts_u[finite]
        if len(pts_u) == 0:
            raise _bad_frame("empty cloud: no finite points", checked.msg.seq)
    return UprightCloud(seq=checked.msg.seq, t=checked.msg.t, points_upright=pts_u,
                        T_world_upright=T_wu, T_map_base=checked.T_map_base,
                        world_up=checked.world_up, joints=checked.joints)


def predict_world_up(req: PredictRequest) -> np.ndarray:
    """A predict request's up: without T_world_camera the world is the camera frame, whose
    up is -y (PROTOCOL.md)."""
    default = HOLOLENS_WORLD_UP if req.T_world_camera is not None else CAMERA_WORLD_UP
    try:
        return resolve_world_up(req.world_up, default)
    except ValueError as e:
        raise _bad_frame(str(e), req.seq) from e
