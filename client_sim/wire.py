"""Building the client's messages (robocal/wire/protocol.py's models) and reading the server's.

Messages are built as the protocol's pydantic models, so a client message that the server
would refuse fails here first, then packed as MessagePack maps (PROTOCOL.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from robocal.geometry.sensors import Sensor
from robocal.geometry.transforms import T_to_list
from robocal.wire.codecs import encode_array
from robocal.wire.protocol import (
    PROTOCOL_VERSION,
    Array,
    Bye,
    Error,
    Frame,
    Hello,
    Reset,
    Result,
    Welcome,
)
from robocal.wire.protocol import Sensor as WireSensor

# "points": send the frame as a float32 camera-frame cloud (what the seed paper's pipeline
# sent) rather than as depth; the others are robocal/wire/codecs.py's depth codecs.
POINTS = "points"


def check_codec(codec: str) -> str:
    """``codec`` if a client can send it; ValueError naming the choices if not."""
    from robocal.wire.codecs import CODECS

    if codec != POINTS and codec not in CODECS:
        raise ValueError(f"unknown codec {codec!r}; choose from "
                         f"{', '.join([*sorted(CODECS), POINTS])}")
    return codec


def pack(msg: BaseModel) -> bytes:
    return msgpack.packb(msg.model_dump(mode="python", exclude_none=True), use_bin_type=True)


def wire_sensor(sensor: Sensor) -> WireSensor:
    """A preset by name (the server has its LUT); anything else with its own LUT."""
    if sensor.preset is not None:
        return WireSensor(preset=sensor.preset, depth_unit_m=sensor.depth_unit_m,
                          depth_kind=sensor.depth_kind, min_m=sensor.min_m, max_m=sensor.max_m)
    return WireSensor(width=sensor.width, height=sensor.height, depth_unit_m=sensor.depth_unit_m,
                      depth_kind=sensor.depth_kind, min_m=sensor.min_m, max_m=sensor.max_m,
                      lut=Array(**encode_array(sensor.lut.astype(np.float32), "zstd")))


def hello(sensor: Sensor | None, world_up: Sequence[float], client: str,
          token: str | None = None) -> Hello:
    return Hello(protocol=PROTOCOL_VERSION, client=client,
                 sensor=wire_sensor(sensor) if sensor is not None else None,
                 world_up=[float(x) for x in world_up], token=token)


def frame(seq: int, t: float, T_world_camera: np.ndarray, T_map_base: np.ndarray | None,
          codec: str, depth: np.ndarray | None = None, points: np.ndarray | None = None,
          sensor: Sensor | None = None, joints: dict[str, float] | None = None) -> Frame:
    """A frame message. ``codec`` "points" turns depth into a raw float32 cloud (needs the
    sensor); recorded clouds always go as points."""
    if depth is not None and codec == POINTS:
        if sensor is None:
            raise ValueError("sending depth as points needs the sensor")
        points, depth = sensor.points(depth), None
    if depth is not None:
        arrays: dict[str, Any] = {"depth": Array(**encode_array(depth, codec))}
    elif points is not None:
        cloud_codec = "raw" if codec in (POINTS, "png", "rvl") else codec  # depth-only codecs
        arrays = {"points": Array(**encode_array(np.asarray(points, np.float32), cloud_codec))}
    else:
        raise ValueError("a frame needs depth or points")
    return Frame(seq=seq, t=t, T_world_camera=T_to_list(T_world_camera),
                 T_map_base=None if T_map_base is None else T_to_list(T_map_base),
                 joints=joints, **arrays)


def reset() -> bytes:
    return pack(Reset())


def bye() -> bytes:
    return pack(Bye())


ServerMessage = Welcome | Result | Error


class UnexpectedMessage(ValueError):
    pass


def parse(data: bytes | str) -> ServerMessage:
    """A server message; UnexpectedMessage for anything that is not one."""
    if isinstance(data, str):
        raise UnexpectedMessage("text message from the server (the protocol sends binary)")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as e:  # noqa: BLE001 - msgpack raises several types on garbage
        raise UnexpectedMessage(f"not MessagePack: {e}") from e
    if not isinstance(obj, dict):
        raise UnexpectedMessage("not a MessagePack map")
    kinds: dict[str, type[BaseModel]] = {"welcome": Welcome, "result": Result, "error": Error}
    kind = obj.get("type")
    if kind not in kinds:
        raise UnexpectedMessage(f"unknown message type {kind!r}")
    try:
        return kinds[kind].model_validate(obj)  # type: ignore[return-value]
    except ValidationError as e:
        raise UnexpectedMessage(f"bad {kind}: {e.errors(include_input=False)[:2]}") from e
