"""hl2ss's wire format for Research Mode depth long throw, and a client for it.

hl2ss (jdibenes/hl2ss) runs a TCP server on the HoloLens 2; its Python client
``viewer/hl2ss.py`` documents the format. This module is our own implementation of that
documented format (both directions: ``robocal.relay.standin`` serves it), with everything we
rely on written once in the constants block below. Read in ``viewer/hl2ss.py`` (versions with
``download_calibration_rm_depth_longthrow`` and ``ipc_rc.ts_get_utc_offset``):

- ports: ``StreamPort.RM_DEPTH_LONGTHROW = 3805``, ``IPCPort.REMOTE_CONFIGURATION = 3809``.
- the client opens the stream and sends its configuration: ``mode`` (u8: 0 data, 1 data +
  pose, 2 calibration), ``divisor`` (u8, frame-rate divisor) and ``png_filter`` (u32,
  ``PNGFilterMode``), little-endian (``_create_configuration_for_rm_depth_longthrow``).
- every packet: header ``<QI`` (timestamp u64, QPC in 100 ns ticks (``TimeBase``, 10 MHz);
  payload size u32), the payload, then in mode 1 the pose: 16 float32 (64 bytes), a 4x4
  that maps the rig node to world for row vectors (``p_world = p_rig @ pose``); a pose that
  could not be located is all zeros (``is_valid_pose``: ``pose[3, 3] != 0``).
- the long-throw payload: a PNG, then the sensor's own ticks (u64). The PNG is 320 x 288,
  4 channels of 8 bits, whose bytes (as a BGRA decoder such as OpenCV's returns them) are
  the depth image (288 x 320 uint16, little-endian) followed by the active-brightness image
  (same shape): ``decode_rm_depth_longthrow`` views the decoded image as uint16 (576, 320)
  and splits it in two. Depth is radial (along the ray), in units of 1/scale metres
  (scale 1000 on a real HL2: mm); 0 is no return.
- mode 2 (calibration): the client sends only the mode byte; the server answers
  ``4 * 320 * 288 + 16 + 1 + 4`` float32: ``uv2x`` and ``uv2y`` (288 x 320 each: each
  pixel's point on the camera's unit plane, x right, y down, z forward), ``extrinsics``
  (4x4, row vectors, rig node to camera: hl2ss_3dcv's ``rignode_to_camera(extrinsics) =
  extrinsics`` and ``camera_to_rignode = inv(extrinsics)``), ``scale`` (1), the undistort
  maps ``mapx``, ``mapy`` (288 x 320 each) and ``K`` (fx, fy, cx, cy).
- remote configuration: command ``0x01`` (``_CMD_GET_UTC_OFFSET``, one byte) answers a u64,
  ``ts_get_utc_offset``: the offset that turns a QPC timestamp into UTC as a Windows
  FILETIME (100 ns ticks since 1601-01-01): ``filetime = qpc + offset``.

hl2ss's long throw has no raw mode; ``PAYLOAD_RAW`` here (the same bytes without the PNG,
as hl2ss's AHAT raw mode lays them out) is an addition of ours, recognised by its size, for
links where PNG's CPU cost matters more than bandwidth.

Conversion to robocal (ROBOT.md): ``T_world_camera = (inv(extrinsics) @ pose).T`` (column
vectors); the LUT is robocal's ``lut`` as is (its axes are OpenCV's: x right, y down, z
forward, checked on a real HL2's table: row 0 has y < 0, column 0 has x < 0); depth goes as
it comes with ``depth_unit_m = 1 / scale``, radial.
"""
from __future__ import annotations

import io
import socket
import struct
from dataclasses import dataclass

import numpy as np

from robocal.geometry.sensors import Sensor

# --- the wire format: one place --------------------------------------------------------------
PORT_RM_DEPTH_LONGTHROW = 3805              # StreamPort.RM_DEPTH_LONGTHROW
PORT_REMOTE_CONFIGURATION = 3809            # IPCPort.REMOTE_CONFIGURATION
MODE_DATA, MODE_DATA_POSE, MODE_CALIBRATION = 0, 1, 2      # StreamMode.MODE_0/1/2
PNG_FILTER_PAETH = 5                        # PNGFilterMode: 0 auto .. 5 paeth, 6 adaptive
CONFIG_LONGTHROW = struct.Struct("<BBI")    # mode, divisor, png_filter
CONFIG_MODE = struct.Struct("<B")           # mode only (calibration)
HEADER = struct.Struct("<QI")               # timestamp (QPC, 100 ns), payload size
POSE_BYTES = 64                             # float32 4x4, row-vector rig -> world
SENSOR_TICKS = struct.Struct("<Q")          # appended to the long-throw payload
WIDTH, HEIGHT = 320, 288                    # Parameters_RM_DEPTH_LONGTHROW
PIXELS = WIDTH * HEIGHT
FPS = 5
CALIBRATION_FLOATS = 4 * PIXELS + 16 + 1 + 4   # uv2x, uv2y, extrinsics, scale, mapx, mapy, K
RC_GET_UTC_OFFSET = struct.Struct("<B")     # ipc_rc._CMD_GET_UTC_OFFSET = 0x01
RC_GET_UTC_OFFSET_CMD = 0x01
RC_UTC_OFFSET = struct.Struct("<Q")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PAYLOAD_PNG, PAYLOAD_RAW = "png", "raw"
RAW_IMAGE_BYTES = 2 * PIXELS * 2            # depth + AB, uint16 each
MAX_PAYLOAD = 16 << 20                      # a sanity bound on the header's size field


class Hl2ssError(ConnectionError):
    """The headset closed the connection, or sent something that is not hl2ss's format."""


# --- packets ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Packet:
    timestamp: int                  # QPC ticks (100 ns)
    payload: bytes
    pose: np.ndarray | None         # float32 (4, 4) row-vector rig -> world, mode 1 only


def pack_packet(p: Packet) -> bytes:
    out = HEADER.pack(p.timestamp, len(p.payload)) + p.payload
    if p.pose is not None:
        out += np.asarray(p.pose, dtype="<f4").reshape(4, 4).tobytes()
    return out


def unpack_packet(data: bytes, mode: int = MODE_DATA_POSE) -> Packet:
    """One whole packet from its bytes (the inverse of pack_packet)."""
    ts, size = HEADER.unpack_from(data)
    end = HEADER.size + size + (POSE_BYTES if mode == MODE_DATA_POSE else 0)
    if len(data) != end:
        raise Hl2ssError(f"packet of {len(data)} bytes, header says {end}")
    pose = None
    if mode == MODE_DATA_POSE:
        pose = np.frombuffer(data, dtype="<f4", count=16, offset=end - POSE_BYTES)
        pose = pose.reshape(4, 4).copy()
    return Packet(ts, bytes(data[HEADER.size:HEADER.size + size]), pose)


# --- the long-throw payload ------------------------------------------------------------------

@dataclass(frozen=True)
class LongThrowFrame:
    timestamp: int                  # QPC ticks
    depth: np.ndarray               # uint16 (288, 320), radial, 1/scale m
    ab: np.ndarray                  # uint16 (288, 320), active brightness
    sensor_ticks: int
    pose: np.ndarray | None         # float32 (4, 4), hl2ss's row-vector convention

    @property
    def located(self) -> bool:
        return is_located(self.pose)


def _bgra_to_rgba(b: bytes) -> bytes:
    a = np.frombuffer(b, dtype=np.uint8).reshape(-1, 4)
    return a[:, [2, 1, 0, 3]].tobytes()


def encode_longthrow(depth: np.ndarray, ab: np.ndarray, sensor_ticks: int = 0,
                     kind: str = PAYLOAD_PNG, compress_level: int = 1) -> bytes:
    """The payload hl2ss sends for one long-throw frame (PNG kind), or our raw kind."""
    depth = np.ascontiguousarray(depth, dtype="<u2")
    ab = np.ascontiguousarray(ab, dtype="<u2")
    if depth.shape != (HEIGHT, WIDTH) or ab.shape != (HEIGHT, WIDTH):
        raise ValueError(f"depth and AB must be {HEIGHT}x{WIDTH}")
    raw = depth.tobytes() + ab.tobytes()
    if kind == PAYLOAD_RAW:
        return raw + SENSOR_TICKS.pack(sensor_ticks)
    from PIL import Image

    # A BGRA decoder must return `raw`: the PNG stores RGBA, so R and B swap here.
    img = Image.frombuffer("RGBA", (WIDTH, HEIGHT), _bgra_to_rgba(raw), "raw", "RGBA", 0, 1)
    buf = io.BytesIO()
    img.save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue() + SENSOR_TICKS.pack(sensor_ticks)


def decode_longthrow(payload: bytes) -> tuple[np.ndarray, np.ndarray, int]:
    """(depth, ab, sensor_ticks) from a long-throw payload, PNG or raw."""
    if len(payload) < SENSOR_TICKS.size:
        raise Hl2ssError("long-throw payload too short")
    body, ticks = payload[:-SENSOR_TICKS.size], SENSOR_TICKS.unpack(payload[-8:])[0]
    if body[:8] == PNG_SIGNATURE:
        from PIL import Image

        try:
            img = Image.open(io.BytesIO(body))
            img.load()
        except Exception as e:  # noqa: BLE001 - Pillow raises several types on garbage
            raise Hl2ssError(f"bad PNG in long-throw payload: {e}") from e
        if img.mode != "RGBA" or img.size != (WIDTH, HEIGHT):
            raise Hl2ssError(f"long-throw PNG is {img.mode} {img.size}, "
                             f"expected RGBA ({WIDTH}, {HEIGHT})")
        raw = _bgra_to_rgba(img.tobytes())      # the same swap, back
    elif len(body) == RAW_IMAGE_BYTES:
        raw = body
    else:
        raise Hl2ssError(f"long-throw payload of {len(body)} bytes is neither PNG nor raw")
    words = np.frombuffer(raw, dtype="<u2").reshape(2 * HEIGHT, WIDTH)
    return words[:HEIGHT].astype(np.uint16), words[HEIGHT:].astype(np.uint16), int(ticks)


# --- calibration -----------------------------------------------------------------------------

@dataclass(frozen=True)
class LongThrowCalibration:
    uv2xy: np.ndarray               # float32 (288, 320, 2), unit plane
    extrinsics: np.ndarray          # float32 (4, 4), row vectors, rig -> camera
    scale: float                    # depth / scale = metres
    undistort_map: np.ndarray       # float32 (288, 320, 2)
    intrinsics: np.ndarray          # float32 (4,): fx, fy, cx, cy

    def sensor(self, min_m: float = 0.4, max_m: float = 4.0) -> Sensor:
        """robocal's Sensor for this lens: the LUT as is, 1/scale m units, radial."""
        return Sensor(width=WIDTH, height=HEIGHT, lut=self.uv2xy, depth_unit_m=1.0 / self.scale,
                      depth_kind="radial", min_m=min_m, max_m=max_m, rate_hz=FPS)


def pack_calibration(c: LongThrowCalibration) -> bytes:
    parts = [c.uv2xy[..., 0].ravel(), c.uv2xy[..., 1].ravel(), np.ravel(c.extrinsics),
             [c.scale], c.undistort_map[..., 0].ravel(), c.undistort_map[..., 1].ravel(),
             np.ravel(c.intrinsics)]
    out = np.concatenate([np.asarray(p, dtype="<f4") for p in parts])
    assert out.size == CALIBRATION_FLOATS
    return out.tobytes()


def unpack_calibration(data: bytes) -> LongThrowCalibration:
    f = np.frombuffer(data, dtype="<f4")
    if f.size != CALIBRATION_FLOATS:
        raise Hl2ssError(f"calibration of {f.size} floats, expected {CALIBRATION_FLOATS}")
    o = 0

    def take(n: int) -> np.ndarray:
        nonlocal o
        o += n
        return f[o - n:o].astype(np.float32)

    uv2x, uv2y = take(PIXELS), take(PIXELS)
    extrinsics, scale = take(16).reshape(4, 4), float(take(1)[0])
    mapx, mapy, k = take(PIXELS), take(PIXELS), take(4)
    shape = (HEIGHT, WIDTH)
    return LongThrowCalibration(np.dstack([uv2x.reshape(shape), uv2y.reshape(shape)]),
                                extrinsics, scale,
                                np.dstack([mapx.reshape(shape), mapy.reshape(shape)]), k)


# --- conventions -----------------------------------------------------------------------------

def is_located(pose: np.ndarray | None) -> bool:
    """hl2ss marks a pose it could not locate with zeros (its test: pose[3, 3] != 0)."""
    return pose is not None and bool(np.any(pose)) and float(pose[3, 3]) != 0.0


def T_world_camera(pose: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """robocal's T_world_camera (column vectors) from hl2ss's row-vector rig pose and the
    row-vector rig-to-camera extrinsics: camera -> rig -> world is inv(E) @ P for row
    vectors, and its transpose for column vectors."""
    P = np.asarray(pose, dtype=np.float64)
    E = np.asarray(extrinsics, dtype=np.float64)
    T = (np.linalg.inv(E) @ P).T
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def hl2ss_pose(T_world_rig: np.ndarray) -> np.ndarray:
    """The other way (for stand-ins): hl2ss's row-vector pose of a rig at T_world_rig."""
    return np.asarray(T_world_rig, dtype=np.float64).T.astype(np.float32)


def hl2ss_extrinsics(T_camera_rig: np.ndarray) -> np.ndarray:
    """hl2ss's row-vector rig-to-camera extrinsics of a camera whose T_camera_rig is given."""
    return np.asarray(T_camera_rig, dtype=np.float64).T.astype(np.float32)


# --- the client ------------------------------------------------------------------------------

def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 1 << 16))
        if not chunk:
            raise Hl2ssError("connection closed by the headset")
        buf.extend(chunk)
    return bytes(buf)


def _connect(host: str, port: int, timeout: float) -> socket.socket:
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except OSError as e:
        raise Hl2ssError(f"cannot reach hl2ss at {host}:{port}: {e}") from e
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


class LongThrowClient:
    """The long-throw stream (mode 1: depth + AB + rig pose), one packet at a time."""

    def __init__(self, host: str, port: int = PORT_RM_DEPTH_LONGTHROW, divisor: int = 1,
                 png_filter: int = PNG_FILTER_PAETH, timeout: float = 10.0) -> None:
        self.host, self.port, self.timeout = host, port, timeout
        self.divisor, self.png_filter = divisor, png_filter
        self._sock: socket.socket | None = None

    def open(self) -> LongThrowClient:
        self._sock = _connect(self.host, self.port, self.timeout)
        self._sock.sendall(CONFIG_LONGTHROW.pack(MODE_DATA_POSE, self.divisor, self.png_filter))
        return self

    def read_packet(self) -> Packet:
        if self._sock is None:
            raise Hl2ssError("not connected")
        try:
            header = _recv_exact(self._sock, HEADER.size)
            ts, size = HEADER.unpack(header)
            if size > MAX_PAYLOAD:
                raise Hl2ssError(f"payload size {size} in a packet header: not hl2ss")
            rest = _recv_exact(self._sock, size + POSE_BYTES)
        except Hl2ssError:
            raise
        except OSError as e:            # a timeout included
            raise Hl2ssError(f"headset stream: {e}") from e
        return unpack_packet(header + rest, MODE_DATA_POSE)

    def next_frame(self) -> LongThrowFrame:
        p = self.read_packet()
        depth, ab, ticks = decode_longthrow(p.payload)
        return LongThrowFrame(p.timestamp, depth, ab, ticks, p.pose)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> LongThrowClient:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _query(host: str, port: int, timeout: float, request: bytes, n: int, what: str) -> bytes:
    """One request, ``n`` bytes of answer, on a connection of its own."""
    sock = _connect(host, port, timeout)
    try:
        sock.sendall(request)
        return _recv_exact(sock, n)
    except Hl2ssError:
        raise
    except OSError as e:
        raise Hl2ssError(f"{what}: {e}") from e
    finally:
        sock.close()


def download_calibration(host: str, port: int = PORT_RM_DEPTH_LONGTHROW,
                         timeout: float = 10.0) -> LongThrowCalibration:
    """Mode 2 on the long-throw port: the LUT, the extrinsics, the scale."""
    return unpack_calibration(_query(host, port, timeout, CONFIG_MODE.pack(MODE_CALIBRATION),
                                     CALIBRATION_FLOATS * 4, "calibration download"))


def get_utc_offset(host: str, port: int = PORT_REMOTE_CONFIGURATION,
                   timeout: float = 10.0) -> int:
    """The headset's QPC-to-UTC (FILETIME) offset, 100 ns ticks."""
    data = _query(host, port, timeout, RC_GET_UTC_OFFSET.pack(RC_GET_UTC_OFFSET_CMD),
                  RC_UTC_OFFSET.size, "UTC offset query")
    return RC_UTC_OFFSET.unpack(data)[0]
