"""Property-based tests of the wire decoding (hypothesis), and a real server under hostile input.

PROTOCOL.md: a bad frame gets an ``error`` with its seq and the session goes on; a bad hello
gets ``error`` and a close. So whatever bytes arrive, the server's decode steps may end in
exactly two ways: a valid value, or the protocol's error path (``ProtocolError`` with a
protocol code, which the server sends as ``error``; for hello, a ``ValueError``, which the
handshake maps to ``bad_hello``). Any other exception is a bug: the stream session turns it
into ``internal`` and /v1/predict into a 500.

The functions under test are the server's own decode steps, in the order it runs them:

- stream: ``robocal.server.stream._unpack`` (bytes -> map), ``Frame.model_validate``
  (ValidationError -> bad_frame, as the session maps it), ``prep.check_frame`` on arrival,
  ``prep.decode_frame`` in the decode pool; the hello: ``Hello.model_validate``,
  ``prep.resolve_world_up``, ``prep.resolve_sensor``;
- /v1/predict: ``robocal.server.predict.parse_request`` (body -> PredictRequest),
  ``prep.check_request``, ``prep.decode_frame``;
- the codecs: ``robocal.wire.codecs.decode_array``.

Deterministic (``derandomize``, no example database), so a CI run is the same run every time.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from robocal.geometry.sensors import Sensor
from robocal.wire.codecs import CODECS, DTYPES, CodecError, decode_array, encode_array
from robocal.wire.protocol import (
    ErrorCode,
    Frame,
    Hello,
    PredictRequest,
    ProtocolError,
    describe_validation_error,
)

# Hostile numbers overflow in numpy on purpose (huge floats, huge LUTs): not news here.
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

prep = pytest.importorskip("robocal.server.prep")
settings_mod = pytest.importorskip("robocal.server.settings")

# Many examples where each costs microseconds; deterministic for CI; no .hypothesis folder.
WIRE = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])

# The server's limits with its default settings (server/runtime.py builds them this way).
_DEFAULTS = settings_mod.Settings()
LIMITS = prep.PrepLimits(max_points=_DEFAULTS.max_points,
                         max_array_bytes=_DEFAULTS.max_points * 12)
CODES = {c.value for c in ErrorCode}
IDENTITY = [1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]

# A small pinhole sensor for depth frames (16 x 12: every decode stays cheap).
SENSOR = Sensor.from_intrinsics(16, 12, 12.0, 12.0, 7.5, 5.5)


# -- the server's decode steps, composed as the server runs them ------------------------------


def _seq_of(obj: dict[str, Any]) -> int | None:
    seq = obj.get("seq")
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else None


def unpack_message(data: bytes) -> dict[str, Any]:
    from robocal.server.stream import _unpack

    return _unpack(data)


def stream_frame(obj: dict[str, Any], sensor: Sensor | None = SENSOR,
                 world_up: tuple[float, float, float] = (0.0, 1.0, 0.0)) -> Any:
    """A frame map through the stream session's steps: validate, check, decode."""
    try:
        frame = Frame.model_validate(obj)
    except ValidationError as e:  # StreamSession._on_frame maps it so
        raise ProtocolError(ErrorCode.bad_frame, describe_validation_error(e),
                            _seq_of(obj)) from e
    checked = prep.check_frame(frame, sensor, np.asarray(world_up, dtype=np.float64), LIMITS)
    return prep.decode_frame(checked, LIMITS)


def stream_message(data: bytes) -> Any:
    """Raw bytes as a session's reader takes them (after hello)."""
    obj = unpack_message(data)
    if obj.get("type") == "frame":
        return stream_frame(obj)
    return obj


def hello_sensor(obj: dict[str, Any]) -> Sensor | None:
    """The handshake's steps; it maps any ValueError to bad_hello."""
    hello = Hello.model_validate(obj)
    world_up = prep.resolve_world_up(hello.world_up, (0.0, 1.0, 0.0))
    assert world_up.shape == (3,) and np.isfinite(world_up).all()
    if hello.sensor is None:
        return None
    return prep.resolve_sensor(hello.sensor, LIMITS)


def predict_body(body: bytes, is_msgpack: bool) -> Any:
    """A /v1/predict body through the route's steps: parse, check, decode."""
    from robocal.server.predict import parse_request

    req = parse_request(body, is_msgpack)
    return prep.decode_frame(prep.check_request(req, LIMITS), LIMITS)


def expect_protocol_outcome(fn: Callable[[], Any], codes: set[str] | None = None) -> Any:
    """Run fn: a value, or a ProtocolError with a protocol code; anything else fails."""
    try:
        return fn()
    except ProtocolError as e:
        assert e.code.value in (codes or CODES), e.code
        assert isinstance(e.message, str)
        return e


def check_cloud(out: Any) -> None:
    """A decoded frame is what the detector takes: (N,3) float32 and finite, N bounded, a
    finite pose and a finite t (the result echoes it, and JSON has no NaN)."""
    if isinstance(out, ProtocolError):
        return
    pts = out.points_upright
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 3
    assert len(pts) <= LIMITS.max_points
    assert np.isfinite(pts).all(), "non-finite points reach the detector"
    assert math.isfinite(out.t)
    assert np.isfinite(out.T_world_upright).all()


# -- strategies ------------------------------------------------------------------------------

# Values MessagePack can carry, nested.
leaves = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
          | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
          | st.binary(max_size=48))
msgpack_values = st.recursive(
    leaves,
    lambda children: (st.lists(children, max_size=4)
                      | st.dictionaries(st.text(max_size=8) | st.integers(-5, 5), children,
                                        max_size=4)),
    max_leaves=16)

hostile_floats = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [0.0, -0.0, 1e-320, 1e38, 3.5e38, 1e300, -1e300, 65504.0, 1.0, -1.0])
hostile_ints = st.integers(-3, 40) | st.sampled_from(
    [-1, 0, 2**31, 2**32 + 3, 2**63 - 1, 2**64 - 1, -(2**63), 10**6])
dims = st.lists(hostile_ints, max_size=4) | st.lists(st.integers(0, 2), max_size=80)
wire_dtypes = st.sampled_from([*DTYPES, "int8", "float64", "", "uint16 "]) | st.text(max_size=6)
wire_codecs = st.sampled_from([*CODECS, "gzip", "", "RAW"]) | st.text(max_size=5)


@st.composite
def arrays_any(draw: st.DrawFn) -> dict[str, Any]:
    """Any array header, hostile ones included: huge or negative dims, wrong byte counts,
    unknown dtypes and codecs, data that is not bytes, missing fields."""
    a: dict[str, Any] = {"dtype": draw(wire_dtypes), "shape": draw(dims),
                         "codec": draw(wire_codecs)}
    dt = DTYPES.get(a["dtype"])
    shape_ok = all(isinstance(s, int) and 0 <= s < 64 for s in a["shape"])
    if dt is not None and shape_ok and draw(st.booleans()):
        n = math.prod(a["shape"]) * dt.itemsize  # the right byte count (for raw), +- a few
        a["data"] = draw(st.binary(min_size=max(0, n + draw(st.integers(-2, 2))),
                                   max_size=max(0, n + 2)))
    else:
        a["data"] = draw(st.binary(max_size=256) | msgpack_values)
    for key in draw(st.sets(st.sampled_from(list(a)), max_size=1)):
        del a[key]
    return a


@st.composite
def encoded_arrays(draw: st.DrawFn, depth: bool) -> tuple[np.ndarray, dict[str, Any]]:
    """A valid array and its encoding with any codec that carries it."""
    if depth:
        shape = (draw(st.integers(0, 12)), draw(st.integers(0, 16)))
        a = draw(st.lists(st.integers(0, 65535) | st.just(0), min_size=math.prod(shape),
                          max_size=math.prod(shape)))
        arr = np.asarray(a, dtype=np.uint16).reshape(shape)
        # PNG has no empty image: encode_array refuses one (tested below).
        codec = draw(st.sampled_from(sorted(c for c in CODECS if arr.size or c != "png")))
    else:
        n = draw(st.integers(0, 20))
        arr = np.asarray(draw(st.lists(st.floats(-100, 100, width=32), min_size=3 * n,
                                       max_size=3 * n)), dtype=np.float32).reshape(n, 3)
        codec = draw(st.sampled_from([c for c, k in CODECS.items()
                                      if k.dtypes is None or "float32" in k.dtypes]))
    return arr, encode_array(arr, codec)


@st.composite
def corrupted(draw: st.DrawFn, data: bytes) -> bytes:
    """A valid encoding damaged: truncated, bytes flipped, bytes appended or inserted."""
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "append", "insert"]))
        if op == "truncate" and buf:
            del buf[draw(st.integers(0, len(buf) - 1)):]
        elif op == "flip" and buf:
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= draw(st.integers(1, 255))
        elif op == "append":
            buf += draw(st.binary(min_size=1, max_size=16))
        else:
            i = draw(st.integers(0, len(buf)))
            buf[i:i] = draw(st.binary(min_size=1, max_size=8))
    return bytes(buf)


def transforms() -> st.SearchStrategy[Any]:
    return st.one_of(
        st.just(IDENTITY),
        st.just([0.0] * 16),
        st.lists(hostile_floats, min_size=16, max_size=16),
        st.lists(st.floats(-2, 2), min_size=0, max_size=20),
        # a rigid rotation about y with any translation (huge ones included)
        st.tuples(st.floats(-math.pi, math.pi), hostile_floats, hostile_floats,
                  hostile_floats).map(lambda v: [
                      math.cos(v[0]), 0, math.sin(v[0]), v[1], 0, 1, 0, v[2],
                      -math.sin(v[0]), 0, math.cos(v[0]), v[3], 0, 0, 0, 1]),
        msgpack_values)


@st.composite
def frame_maps(draw: st.DrawFn) -> dict[str, Any]:
    """Frame-shaped maps: each field valid, hostile, absent or of the wrong type."""
    m: dict[str, Any] = {"type": "frame"}
    m["seq"] = draw(st.integers(0, 2**63 - 1) | msgpack_values)
    m["t"] = draw(hostile_floats | msgpack_values)
    m["T_world_camera"] = draw(transforms())
    if draw(st.booleans()):
        m["T_map_base"] = draw(transforms())
    which = draw(st.sampled_from(["points", "depth", "both", "neither"]))
    if which in ("points", "both"):
        m["points"] = draw(arrays_any() | encoded_arrays(depth=False).map(lambda x: x[1]))
    if which in ("depth", "both"):
        m["depth"] = draw(arrays_any() | encoded_arrays(depth=True).map(lambda x: x[1]))
    for key in draw(st.sets(st.sampled_from(list(m)), max_size=1)):
        del m[key]
    return m


# -- the codecs ------------------------------------------------------------------------------


def expect_array(dtype: Any, shape: Any, codec: Any, data: Any, max_bytes: int) -> None:
    try:
        out = decode_array(dtype, shape, codec, data, max_bytes)
    except CodecError:
        return
    assert out.dtype == DTYPES[dtype] and out.shape == tuple(shape)
    assert out.nbytes <= max_bytes


@WIRE
@given(arrays_any())
def test_decode_array_any_header(a: dict[str, Any]) -> None:
    """Any header fields (the Array model's validation bypassed): CodecError or the array."""
    expect_array(a.get("dtype", "uint16"), a.get("shape", []), a.get("codec", "raw"),
                 a.get("data", b""), LIMITS.max_array_bytes)


@WIRE
@given(st.sampled_from(sorted(CODECS)), st.sampled_from(sorted(DTYPES)),
       st.lists(st.integers(0, 40), min_size=1, max_size=3), st.binary(max_size=600))
def test_decode_array_random_payload(codec: str, dtype: str, shape: list[int],
                                     data: bytes) -> None:
    """Random bytes under every codec, for plausible shapes."""
    expect_array(dtype, shape, codec, data, LIMITS.max_array_bytes)


@WIRE
@given(st.sampled_from(sorted(CODECS)),
       st.lists(st.sampled_from([0, 1, 7, 2**20, 2**31, 2**40, 2**62]), min_size=1,
                max_size=3),
       st.binary(max_size=64))
def test_decode_array_huge_shapes(codec: str, shape: list[int], data: bytes) -> None:
    """A shape far beyond the limit is refused before anything is allocated."""
    expect_array("uint16", shape, codec, data, LIMITS.max_array_bytes)


@WIRE
@given(st.data())
def test_decode_array_corrupted_encodings(data: st.DataObject) -> None:
    """Valid encodings, damaged: the decoders' deep paths (zstd frames, lz4 blocks, PNG
    chunks, RVL's variable-length codes) see plausible but wrong input."""
    arr, enc = data.draw(encoded_arrays(depth=data.draw(st.booleans())))
    bad = data.draw(corrupted(enc["data"]))
    expect_array(enc["dtype"], enc["shape"], enc["codec"], bad, LIMITS.max_array_bytes)


@WIRE
@given(st.data())
def test_decode_array_roundtrip(data: st.DataObject) -> None:
    arr, enc = data.draw(encoded_arrays(depth=data.draw(st.booleans())))
    out = decode_array(enc["dtype"], enc["shape"], enc["codec"], enc["data"],
                       LIMITS.max_array_bytes)
    np.testing.assert_array_equal(out, arr)


@WIRE
@given(st.sampled_from(["zstd", "lz4"]), st.integers(1, 64))
def test_decompression_bomb_refused(codec: str, factor: int) -> None:
    """A payload that inflates beyond its shape is refused, not decompressed in full."""
    big = np.zeros(4096 * factor, dtype=np.uint16)
    enc = encode_array(big, codec)
    with pytest.raises(CodecError):
        decode_array("uint16", [16], codec, enc["data"], LIMITS.max_array_bytes)


def test_png_refuses_empty_images() -> None:
    for shape in ((0, 4), (3, 0)):
        with pytest.raises(CodecError):
            encode_array(np.zeros(shape, np.uint16), "png")


# -- the stream's messages -------------------------------------------------------------------


@WIRE
@given(st.binary(max_size=512))
def test_stream_any_bytes(data: bytes) -> None:
    expect_protocol_outcome(lambda: stream_message(data), {"bad_frame"})


@WIRE
@given(msgpack_values)
def test_stream_any_msgpack_value(value: Any) -> None:
    data = msgpack.packb(value, use_bin_type=True)
    out = expect_protocol_outcome(lambda: unpack_message(data), {"bad_frame"})
    assert isinstance(out, ProtocolError) == (not isinstance(value, dict))


@WIRE
@given(st.dictionaries(st.sampled_from(["type", "seq", "t", "depth", "points",
                                        "T_world_camera", "T_map_base", "x"]),
                       msgpack_values, max_size=7))
def test_stream_any_msgpack_map(obj: dict[str, Any]) -> None:
    obj = {**obj, "type": "frame"}
    data = msgpack.packb(obj, use_bin_type=True)
    check_cloud(expect_protocol_outcome(lambda: stream_message(data), {"bad_frame"}))


@WIRE
@given(frame_maps())
def test_stream_frame_maps(obj: dict[str, Any]) -> None:
    """Frames with any mix of valid and hostile fields: bad_frame (with the frame's seq when
    it has an integer one) or a cloud the detector can take."""
    out = expect_protocol_outcome(lambda: stream_frame(obj), {"bad_frame"})
    if isinstance(out, ProtocolError) and out.seq is not None:
        assert out.seq == obj.get("seq")
    check_cloud(out)


@WIRE
@given(st.data())
def test_stream_valid_frames_decode(data: st.DataObject) -> None:
    """Well-formed frames with valid arrays and poses decode (or are refused as empty)."""
    depth = data.draw(st.booleans())
    if depth:  # the sensor's shape, every pixel in range
        enc = encode_array(np.full((12, 16), 1500, np.uint16),
                           data.draw(st.sampled_from(sorted(CODECS))))
    else:
        _, enc = data.draw(encoded_arrays(depth=False))
    obj = {"type": "frame", "seq": 3, "t": 0.0, "T_world_camera": IDENTITY,
           ("depth" if depth else "points"): enc}
    out = expect_protocol_outcome(lambda: stream_frame(obj), {"bad_frame"})
    check_cloud(out)
    if depth:
        assert not isinstance(out, ProtocolError) and len(out.points_upright) == 16 * 12


@st.composite
def sensor_maps(draw: st.DrawFn) -> dict[str, Any]:
    s: dict[str, Any] = {}
    if draw(st.booleans()):
        s["preset"] = draw(st.sampled_from(["hl2_longthrow", "hl2_ahat", "hl1_longthrow",
                                            "kinect"]))
    for key, strat in (("width", hostile_ints), ("height", hostile_ints),
                       ("depth_unit_m", hostile_floats), ("min_m", hostile_floats),
                       ("max_m", hostile_floats),
                       ("depth_kind", st.sampled_from(["radial", "planar", "sphere"]))):
        if draw(st.booleans()):
            s[key] = draw(strat)
    if draw(st.booleans()):
        s["intrinsics"] = draw(st.fixed_dictionaries(
            {"fx": hostile_floats, "fy": hostile_floats, "cx": hostile_floats,
             "cy": hostile_floats}) | msgpack_values)
    if draw(st.booleans()):
        w, h = s.get("width", 4), s.get("height", 3)
        if (isinstance(w, int) and isinstance(h, int) and 0 < w <= 16 and 0 < h <= 16
                and draw(st.booleans())):
            lut = np.asarray(draw(st.lists(hostile_floats, min_size=w * h * 2,
                                           max_size=w * h * 2)), np.float32)
            s["lut"] = encode_array(lut.reshape(h, w, 2), draw(st.sampled_from(
                ["raw", "zstd", "lz4"])))
        else:
            s["lut"] = draw(arrays_any())
    return s


@settings(WIRE, max_examples=100)  # a preset's LUT and a full depth frame per example
@given(st.fixed_dictionaries({"type": st.just("hello"), "protocol": st.just(1)},
                             optional={"client": msgpack_values, "sensor": sensor_maps(),
                                       "world_up": st.lists(hostile_floats, max_size=4),
                                       "token": msgpack_values}))
def test_hello_any(obj: dict[str, Any]) -> None:
    """Any hello: a ValueError (bad_hello) or a usable sensor; and then a depth frame through
    that sensor never raises anything but bad_frame, and gives finite points."""
    try:
        sensor = hello_sensor(obj)
    except ValueError:
        return
    if sensor is None:
        return
    assert sensor.width * sensor.height <= LIMITS.max_points
    depth = np.full((sensor.height, sensor.width), 1000, np.uint16)
    frame = {"type": "frame", "seq": 1, "t": 0.0, "T_world_camera": IDENTITY,
             "depth": encode_array(depth, "zstd")}
    check_cloud(expect_protocol_outcome(lambda: stream_frame(frame, sensor), {"bad_frame"}))


@WIRE
@given(st.dictionaries(st.text(max_size=10), msgpack_values, max_size=6))
def test_hello_any_map(obj: dict[str, Any]) -> None:
    with contextlib.suppress(ValueError):  # the handshake's bad_hello
        hello_sensor(obj)


# -- /v1/predict bodies ----------------------------------------------------------------------


@WIRE
@given(st.binary(max_size=512), st.booleans())
def test_predict_any_body(body: bytes, is_msgpack: bool) -> None:
    expect_protocol_outcome(lambda: predict_body(body, is_msgpack), {"bad_frame"})


@WIRE
@given(frame_maps(), st.one_of(st.none(), sensor_maps()), st.booleans())
def test_predict_frame_maps(obj: dict[str, Any], sensor: dict[str, Any] | None,
                            as_json: bool) -> None:
    body_obj = {k: v for k, v in obj.items() if k != "type"}
    if sensor is not None:
        body_obj["sensor"] = sensor
    if as_json:
        import base64
        import json

        def jsonable(v: Any) -> Any:
            if isinstance(v, bytes):
                return base64.b64encode(v).decode()
            if isinstance(v, dict):
                return {str(k): jsonable(x) for k, x in v.items()}
            if isinstance(v, list):
                return [jsonable(x) for x in v]
            return v

        body = json.dumps(jsonable(body_obj)).encode()
    else:
        body = msgpack.packb(body_obj, use_bin_type=True)
    check_cloud(expect_protocol_outcome(lambda: predict_body(body, not as_json),
                                        {"bad_frame"}))


@WIRE
@given(st.dictionaries(st.sampled_from(["seq", "t", "points", "depth", "T_world_camera",
                                        "T_map_base", "sensor", "world_up"]),
                       msgpack_values, max_size=8))
def test_predict_any_map(obj: dict[str, Any]) -> None:
    body = msgpack.packb(obj, use_bin_type=True)
    check_cloud(expect_protocol_outcome(lambda: predict_body(body, True), {"bad_frame"}))


@pytest.mark.parametrize("t", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_t_is_bad_frame(t: float) -> None:
    """t comes back in the result: a JSON answer cannot carry it (it was a 500)."""
    frame = {**_points_frame(2), "t": t}
    e = expect_protocol_outcome(lambda: stream_frame(frame), {"bad_frame"})
    assert isinstance(e, ProtocolError) and e.seq == 2
    body = msgpack.packb({k: v for k, v in frame.items() if k != "type"}, use_bin_type=True)
    assert isinstance(expect_protocol_outcome(lambda: predict_body(body, True)), ProtocolError)


@pytest.mark.parametrize("spec", [{"depth_unit_m": float("inf")}, {"max_m": float("inf")},
                                  {"min_m": float("nan")}])
def test_non_finite_sensor_range_is_bad_hello(spec: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        hello_sensor({"type": "hello", "protocol": 1,
                      "sensor": {"preset": "hl2_longthrow", **spec}})


def _pitched(deg: float) -> list[float]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [1.0, 0, 0, 0, 0, c, -s, 0, 0, s, c, 0, 0, 0, 0, 1]


def test_huge_coordinates_stay_finite() -> None:
    """Finite float32 coordinates near 3e38 overflow to inf in the upright transform of a
    pitched camera (found by these tests; server/prep.py drops them since)."""
    for n_normal in (0, 5):  # only huge points: bad_frame; else the finite ones remain
        pts = np.full((10 + n_normal, 3), 3e38, np.float32)
        pts[10:] = 1.0
        obj = {"type": "frame", "seq": 1, "t": 0.0, "T_world_camera": _pitched(30),
               "points": encode_array(pts, "raw")}
        out = expect_protocol_outcome(lambda obj=obj: stream_frame(obj), {"bad_frame"})
        check_cloud(out)
        assert isinstance(out, ProtocolError) == (n_normal == 0)


def test_predict_request_model_matches_frame() -> None:
    """PredictRequest takes the frame's fields (the property tests above feed both)."""
    assert set(Frame.model_fields) - {"type"} <= set(PredictRequest.model_fields)


# -- a real server under a burst of hostile messages -----------------------------------------


def _points_frame(seq: int, n: int = 1500) -> dict[str, Any]:
    rng = np.random.default_rng(seq)
    pts = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.5, 0.5, n),
                           rng.uniform(1.0, 3.0, n)]).astype(np.float32)
    return {"type": "frame", "seq": seq, "t": 0.2 * seq, "T_world_camera": IDENTITY,
            "points": encode_array(pts, "raw")}


def _hostile_messages() -> Iterator[tuple[bytes | str, str]]:
    """(message, kind) for one session, after hello; kind: "frame" (a frame with an integer
    seq), "wait" (one whose answer to wait for before the next), "message" (anything else
    that must get an error), "silent" (reset: no answer).

    Frames get seqs 1000, 1001, ... Every message but ``reset`` must be answered: an
    ``error`` (with its seq for a frame that has one), or for a frame whose payload only the
    decode pool finds corrupt and that a newer frame replaced first, a count in a later
    result's ``dropped``.
    """
    rng = np.random.default_rng(7)
    seq = iter(range(1000, 10**6))

    def frame(**fields: Any) -> bytes:
        m = {"type": "frame", "seq": next(seq), "t": 0.0, "T_world_camera": IDENTITY,
             **fields}
        return msgpack.packb(m, use_bin_type=True)

    good = _points_frame(0)["points"]
    z = encode_array(np.zeros((500, 3), np.float32), "zstd")
    yield b"", "message"
    for _ in range(4):
        yield rng.bytes(int(rng.integers(1, 300))), "message"
    for v in ([1, 2, 3], 5, "frame", None, 2.5):
        yield msgpack.packb(v), "message"
    yield "a text message", "message"
    yield msgpack.packb({"type": "nope", "seq": 3}), "message"  # not a frame: seq not kept
    yield msgpack.packb({"seq": 4}), "message"
    yield msgpack.packb({"type": "hello", "protocol": 1}), "message"
    yield msgpack.packb({"type": "frame", "seq": "abc"}), "message"
    yield msgpack.packb({"type": "frame", "seq": True, "t": 0}), "message"
    hostile_fields: list[dict[str, Any]] = [
        {},  # neither depth nor points
        {"points": good, "depth": good},
        {"points": good, "T_world_camera": [float("nan")] * 16},
        {"points": good, "T_world_camera": [0.0] * 16},
        {"points": good, "T_world_camera": IDENTITY[:15]},
        {"points": good, "T_world_camera": [2.0, *IDENTITY[1:]]},
        {"points": good, "T_map_base": "no"},
        {"points": {**good, "shape": [-1, 3]}},
        {"points": {**good, "shape": [2**40, 3]}},
        {"points": {**good, "shape": [2**63 - 1, 3], "codec": "zstd"}},
        {"points": {**good, "shape": [10**6, 3]}},
        {"points": {**good, "shape": [1499, 3]}},  # wrong byte count
        {"points": {**good, "shape": [0, 3]}},
        {"points": {**good, "shape": [500, 4]}},
        {"points": {**good, "dtype": "int64"}},
        {"points": {**good, "codec": "gzip"}},
        {"points": {**good, "codec": "png"}},
        {"points": {**good, "data": "text"}},
        {"points": {"dtype": "float32", "shape": [3, 3]}},
        {"depth": encode_array(np.ones((4, 4), np.uint16), "raw")},  # no sensor in hello
    ]
    for fields in hostile_fields:
        yield frame(**fields), "frame"
    # Corrupt payloads that pass the checks on arrival and fail in the decode pool: once
    # each waiting for its answer (so the decode pool's error path runs), then in a burst
    # (so most are replaced by the next before they run, and counted as dropped).
    for kind in ("wait", "frame"):
        for codec in ("zstd", "lz4"):
            enc = encode_array(np.ones((500, 3), np.float32), codec)
            yield frame(points={**enc, "data": rng.bytes(200)}), kind
            yield frame(points={**enc, "data": enc["data"][: len(enc["data"]) // 2]}), kind
        yield frame(points={**z, "shape": [400, 3]}), kind  # holds more than the shape
        inf = np.full((300, 3), np.inf, np.float32)
        yield frame(points=encode_array(inf, "raw")), kind  # no finite point
    yield msgpack.packb({"type": "reset"}), "silent"


def _recv_until(ws: Any, seq: int, timeout_s: float) -> list[dict[str, Any]]:
    """Messages until the answer (result or error) to ``seq``."""
    out: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout_s
    while True:
        raw = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        msg = msgpack.unpackb(raw, raw=False)
        out.append(msg)
        if msg.get("seq") == seq and msg["type"] in ("result", "error"):
            return out


def _hello(client: str) -> bytes:
    return msgpack.packb({"type": "hello", "protocol": 1, "client": client})


@pytest.fixture(scope="module")
def server() -> Iterator[Any]:
    from robocal.client_sim.server_process import ServerProcess

    proc = ServerProcess().start()
    try:
        proc.wait_ready(180.0)
        yield proc
    finally:
        proc.stop()


@pytest.mark.slow
def test_real_server_hostile_burst(server: Any) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    # A well-behaved session streams throughout, in its own thread.
    good: dict[str, Any] = {"results": [], "errors": [], "stop": threading.Event()}

    def well_behaved() -> None:
        try:
            with connect(server.ws, max_size=2**24) as ws:
                ws.send(_hello("good"))
                assert msgpack.unpackb(ws.recv(timeout=30))["type"] == "welcome"
                seq = 0
                while not good["stop"].is_set():
                    ws.send(msgpack.packb(_points_frame(seq), use_bin_type=True))
                    for msg in _recv_until(ws, seq, 60):
                        kind = "results" if msg["type"] == "result" else "errors"
                        good[kind].append((time.monotonic(), msg))
                    seq += 1
                ws.send(msgpack.packb({"type": "bye"}))
        except Exception as e:  # noqa: BLE001 - reported by the main thread
            good["errors"].append((time.monotonic(), repr(e)))

    thread = threading.Thread(target=well_behaved, daemon=True)
    thread.start()
    try:
        t_start = time.monotonic()
        with connect(server.ws, max_size=2**24) as ws:
            ws.send(_hello("hostile"))
            assert msgpack.unpackb(ws.recv(timeout=30))["type"] == "welcome"
            _hostile_burst(ws)
            # A message over max_message_bytes closes this session with 1009, cleanly.
            ws.send(b"\x00" * (_DEFAULTS.max_message_bytes + 1))
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    ws.recv(timeout=30)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009

        # A bad first message: bad_hello and close 1003.
        with connect(server.ws) as ws:
            ws.send(b"\xc1garbage")
            err = msgpack.unpackb(ws.recv(timeout=30))
            assert err["type"] == "error" and err["code"] == "bad_hello"
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=30)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1003

        _hostile_predicts(server.http)
        t_end = time.monotonic()

        # The well-behaved session was served during all that, and after it.
        deadline = time.monotonic() + 60
        while (not any(t > t_end for t, _ in good["results"])
               and time.monotonic() < deadline and thread.is_alive()):
            time.sleep(0.1)
    finally:
        good["stop"].set()
        thread.join(60)
    assert not good["errors"], good["errors"]
    times = [t for t, _ in good["results"]]
    assert any(t_start <= t <= t_end for t in times), "no result for the good session during"
    assert any(t > t_end for t in times), "no result for the good session after"
    assert httpx.get(f"{server.http}/readyz", timeout=10).status_code == 200


def _hostile_burst(ws: Any) -> None:
    """Send every hostile message, then one valid frame; check how each was answered."""
    expected, frame_seqs, seqs, replies = 0, set(), set(), []
    for msg, kind in _hostile_messages():
        ws.send(msg)
        expected += kind != "silent"
        if kind in ("frame", "wait"):
            frame_seqs.add(msgpack.unpackb(msg)["seq"])
        if kind == "wait":
            waited = _recv_until(ws, msgpack.unpackb(msg)["seq"], 90)
            assert waited[-1]["type"] == "error" and waited[-1]["code"] == "bad_frame"
            replies += waited
        if kind == "message" and _is_map(msg):  # a non-frame's seq is echoed too
            seqs.add(msgpack.unpackb(msg).get("seq"))
    last = 999_999
    ws.send(msgpack.packb(_points_frame(last), use_bin_type=True))
    replies += _recv_until(ws, last, 90)

    errors = [m for m in replies if m["type"] == "error"]
    results = [m for m in replies if m["type"] == "result"]
    assert all(m["type"] in ("error", "result") for m in replies), replies
    assert all(e["code"] in ("bad_frame", "bad_hello") for e in errors), \
        [e for e in errors if e["code"] not in ("bad_frame", "bad_hello")]
    assert [r["seq"] for r in results] == [last]
    dropped = results[0]["dropped"]
    # Every hostile message answered once: an error, or (replaced) in ``dropped``.
    assert len(errors) + dropped == expected, (len(errors), dropped, expected)
    answered = [e["seq"] for e in errors if e.get("seq") is not None]
    assert len(answered) == len(set(answered)) and set(answered) <= frame_seqs | seqs
    # Each frame answered once: an error with its seq, or replaced (in ``dropped``).
    assert len(frame_seqs & set(answered)) + dropped == len(frame_seqs)


def _hostile_predicts(http: str) -> None:
    """/v1/predict: hostile bodies are 400 with a protocol code, never a 500."""
    frame = {k: v for k, v in _points_frame(4).items() if k != "type"}
    bodies = [
        (b"\xc1\x00", "application/msgpack"),
        (b"[1,2]", "application/json"),
        (b"{", "application/json"),
        (msgpack.packb([1]), "application/msgpack"),
        (msgpack.packb({"points": {"dtype": "float32", "shape": [2**40, 3], "codec": "raw",
                                   "data": b""}}), "application/msgpack"),
        (b'{"points": {"dtype": "float32", "shape": [2, 3], "codec": "zstd", "data": "AAAA"}}',
         "application/json"),
        # t is echoed in the answer, and a JSON answer cannot carry NaN (it was a 500)
        (msgpack.packb({**frame, "t": float("nan")}, use_bin_type=True), "application/msgpack"),
    ]
    for body, ctype in bodies:
        r = httpx.post(f"{http}/v1/predict", content=body, headers={"content-type": ctype},
                       timeout=60)
        assert r.status_code == 400 and r.json()["code"] == "bad_frame", (body[:80], r.text)
    r = httpx.post(f"{http}/v1/predict", content=msgpack.packb(frame, use_bin_type=True),
                   headers={"content-type": "application/msgpack"}, timeout=60)
    assert r.status_code == 200 and "detections" in r.json(), r.text


def _is_map(data: bytes | str) -> bool:
    if isinstance(data, str):
        return False
    try:
        return isinstance(msgpack.unpackb(data, raw=False), dict)
    except Exception:  # noqa: BLE001 - garbage on purpose
        return False
