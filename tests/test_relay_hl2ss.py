"""hl2ss's long-throw format: the stand-in's bytes parse back to what it meant to send."""
from __future__ import annotations

import socket
import struct

import numpy as np
import pytest

from robocal.geometry.transforms import inv_T
from robocal.relay import hl2ss
from robocal.relay.standin import StandIn, StandInFrame, StandInScene, default_T_camera_rig


def _scene(n: int = 4, seed: int = 0) -> StandInScene:
    """Frames without rendering: random depth, random camera poses (the format's test)."""
    from robocal.geometry.sensors import Sensor
    from robocal.geometry.transforms import make_T, rot_y

    rng = np.random.default_rng(seed)
    frames = [StandInFrame(t=100.0 + 0.2 * k,
                           depth=rng.integers(0, 5000, (288, 320)).astype(np.uint16),
                           T_world_camera=make_T(rot_y(0.3 * k), rng.uniform(-3, 3, 3)),
                           T_map_base=np.eye(4)) for k in range(n)]
    lut = Sensor.from_preset("hl2_longthrow").lut
    return StandInScene(frames, np.eye(4), lut, scenario=None)


@pytest.mark.parametrize("kind", [hl2ss.PAYLOAD_PNG, hl2ss.PAYLOAD_RAW])
def test_payload_round_trip(kind: str) -> None:
    rng = np.random.default_rng(1)
    depth = rng.integers(0, 65535, (288, 320)).astype(np.uint16)
    ab = rng.integers(0, 65535, (288, 320)).astype(np.uint16)
    payload = hl2ss.encode_longthrow(depth, ab, sensor_ticks=987654321, kind=kind)
    if kind == hl2ss.PAYLOAD_PNG:
        assert payload[:8] == hl2ss.PNG_SIGNATURE
        # The PNG itself is RGBA8 320 x 288: IHDR width, height, bit depth 8, colour type 6.
        assert struct.unpack(">IIBB", payload[16:26]) == (320, 288, 8, 6)
        # A BGRA reading of its pixels is the raw depth buffer (what hl2ss's OpenCV gives).
        import io

        from PIL import Image
        rgba = np.asarray(Image.open(io.BytesIO(payload[:-8])))
        bgra = rgba[..., [2, 1, 0, 3]].reshape(-1)
        assert bgra[:8].tobytes() == depth.tobytes()[:8]
    else:
        assert len(payload) == 288 * 320 * 4 + 8
    d, a, ticks = hl2ss.decode_longthrow(payload)
    assert np.array_equal(d, depth) and np.array_equal(a, ab) and ticks == 987654321


def test_packet_bytes_layout() -> None:
    pose = np.arange(16, dtype=np.float32).reshape(4, 4)
    b = hl2ss.pack_packet(hl2ss.Packet(0x0102030405060708, b"abc", pose))
    assert b[:12] == struct.pack("<QI", 0x0102030405060708, 3) and b[12:15] == b"abc"
    assert len(b) == 12 + 3 + 64 and np.frombuffer(b[15:], "<f4").tolist() == list(range(16))
    p = hl2ss.unpack_packet(b)
    assert p.timestamp == 0x0102030405060708 and p.payload == b"abc"
    assert np.array_equal(p.pose, pose)
    assert hl2ss.unpack_packet(b[:15], hl2ss.MODE_DATA).pose is None
    with pytest.raises(hl2ss.Hl2ssError):
        hl2ss.unpack_packet(b[:-1])


def test_calibration_layout_round_trip() -> None:
    s = StandIn(_scene(1))
    c = s.calibration()
    data = hl2ss.pack_calibration(c)
    assert len(data) == (4 * 288 * 320 + 21) * 4
    f = np.frombuffer(data, "<f4")
    assert f[288 * 320 * 2 + 16] == 1000.0                      # scale after the extrinsics
    back = hl2ss.unpack_calibration(data)
    assert np.array_equal(back.uv2xy, c.uv2xy) and np.array_equal(back.extrinsics, c.extrinsics)
    assert back.scale == 1000.0 and np.array_equal(back.intrinsics, c.intrinsics)
    sensor = back.sensor()
    assert sensor.depth_unit_m == pytest.approx(0.001) and sensor.depth_kind == "radial"


def test_pose_conventions() -> None:
    """Row-vector rig pose + row-vector rig-to-camera extrinsics -> T_world_camera."""
    T_world_camera = _scene(3).frames[2].T_world_camera
    T_camera_rig = default_T_camera_rig()
    pose = hl2ss.hl2ss_pose(T_world_camera @ T_camera_rig)
    E = hl2ss.hl2ss_extrinsics(T_camera_rig)
    # hl2ss's own reading: a camera-frame point p (row) goes to world as p @ inv(E) @ pose.
    p_cam = np.array([0.3, -0.2, 2.0, 1.0])
    p_world_hl2ss = p_cam @ np.linalg.inv(E.astype(np.float64)) @ pose.astype(np.float64)
    T = hl2ss.T_world_camera(pose, E)
    np.testing.assert_allclose(T @ p_cam, p_world_hl2ss, atol=1e-9)
    np.testing.assert_allclose(T, T_world_camera, atol=1e-6)
    assert not hl2ss.is_located(np.zeros((4, 4), np.float32)) and hl2ss.is_located(pose)


def test_real_lut_axes_are_opencv() -> None:
    """The real HL2 table (hl2ss's uv2xy): x grows to the right, y downwards."""
    from pathlib import Path

    lut = np.load(Path(__file__).parents[1] / "model/lenses/hl2_longthrow_uv2xy_hl2ss.npy")
    assert lut[144, 0, 0] < 0 < lut[144, -1, 0] and lut[0, 160, 1] < 0 < lut[-1, 160, 1]


def test_standin_and_client_over_tcp() -> None:
    scene = _scene(4)
    with StandIn(scene, rate_hz=50.0, unlocated=frozenset({2}), clock_offset_s=3.5) as s:
        cal = hl2ss.download_calibration("127.0.0.1", s.port)
        assert np.array_equal(cal.uv2xy, scene.lut.astype(np.float32)) and cal.scale == 1000.0
        offset = hl2ss.get_utc_offset("127.0.0.1", s.rc_port)
        assert offset == s.utc_offset_ticks
        with hl2ss.LongThrowClient("127.0.0.1", s.port) as c:
            for k in range(4):
                raw = s.packet(k)       # what the stand-in means to send, byte for byte
                f = c.next_frame()
                assert f.timestamp == raw.timestamp
                d, _, _ = hl2ss.decode_longthrow(raw.payload)
                assert np.array_equal(f.depth, d) and np.array_equal(f.depth, scene.frames[k].depth)
                assert np.array_equal(f.pose, raw.pose)
                if k == 2:
                    assert not f.located
                    continue
                T = hl2ss.T_world_camera(f.pose, cal.extrinsics)
                np.testing.assert_allclose(T, scene.frames[k].T_world_camera, atol=1e-6)
                # The clock: the stand-in's offset corrected, the robot's time comes back.
                t = s.clock.to_robot(f.timestamp)
                assert t == pytest.approx(scene.t_robot(k), abs=1e-6)
                assert offset + f.timestamp > 0


def test_standin_drop_breaks_the_stream() -> None:
    with StandIn(_scene(3), rate_hz=20.0) as s:
        c = hl2ss.LongThrowClient("127.0.0.1", s.port, timeout=5).open()
        c.next_frame()
        s.drop()
        with pytest.raises(hl2ss.Hl2ssError):
            for _ in range(3):
                c.next_frame()
        c.close()
        s.pause()
        with pytest.raises(hl2ss.Hl2ssError):
            hl2ss.download_calibration("127.0.0.1", s.port, timeout=1)
        s.resume()
        assert hl2ss.download_calibration("127.0.0.1", s.port).scale == 1000.0


def test_client_refuses_garbage() -> None:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    c = hl2ss.LongThrowClient("127.0.0.1", srv.getsockname()[1], timeout=5).open()
    conn, _ = srv.accept()
    assert conn.recv(6) == struct.pack("<BBI", 1, 1, 5)      # mode 1, divisor 1, Paeth
    conn.sendall(struct.pack("<QI", 1, 0xFFFFFFF0))
    with pytest.raises(hl2ss.Hl2ssError, match="not hl2ss"):
        c.read_packet()
    c.close()
    conn.close()
    srv.close()
    assert inv_T(np.eye(4)).shape == (4, 4)
