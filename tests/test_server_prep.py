"""server/prep.py: sensors from the protocol's Sensor, frame checks, the upright cloud."""

from __future__ import annotations

import numpy as np
import pytest

from robocal.geometry.sensors import PRESETS, Sensor, lut_from_intrinsics
from robocal.geometry.transforms import T_to_list, make_T, rot_y
from robocal.geometry.upright import R_zup_from_yup
from robocal.server.prep import PrepLimits, check_frame, decode_frame, resolve_sensor
from robocal.wire.codecs import encode_array
from robocal.wire.protocol import ErrorCode, Frame, ProtocolError
from robocal.wire.protocol import Sensor as SensorMsg

LIMITS = PrepLimits(max_points=512 * 512, max_array_bytes=512 * 512 * 12)
UP = np.array([0.0, 1.0, 0.0])


def test_sensor_presets_keep_their_own_values_unless_overridden() -> None:
    ahat = resolve_sensor(SensorMsg.model_validate({"preset": "hl2_ahat"}), LIMITS)
    assert (ahat.width, ahat.height, ahat.min_m, ahat.max_m) == (512, 512, 0.1, 1.0)
    np.testing.assert_array_equal(ahat.lut, Sensor.from_preset("hl2_ahat").lut)
    lt = resolve_sensor(SensorMsg.model_validate({"preset": "hl2_longthrow", "max_m": 3.0}),
                        LIMITS)
    assert (lt.min_m, lt.max_m) == (PRESETS["hl2_longthrow"]["min_m"], 3.0)
    with pytest.raises(ValueError, match="320 x 288"):
        resolve_sensor(SensorMsg.model_validate({"preset": "hl2_longthrow", "width": 640}),
                       LIMITS)
    with pytest.raises(ValueError, match="min_m"):
        resolve_sensor(SensorMsg.model_validate({"preset": "hl2_longthrow", "min_m": 5.0}),
                       LIMITS)


def test_sensor_from_lut_or_intrinsics() -> None:
    lut = lut_from_intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    a = resolve_sensor(SensorMsg.model_validate(
        {"width": 64, "height": 48, "depth_kind": "planar",
         "lut": encode_array(lut, "zstd")}), LIMITS)
    b = resolve_sensor(SensorMsg.model_validate(
        {"width": 64, "height": 48, "depth_kind": "planar",
         "intrinsics": {"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}}), LIMITS)
    np.testing.assert_array_equal(a.lut, b.lut)
    assert a.depth_kind == "planar"
    for bad in ({"width": 64, "height": 48},  # neither lut nor intrinsics
                {"height": 48, "intrinsics": {"fx": 1, "fy": 1, "cx": 0, "cy": 0}},
                {"width": 64, "height": 48, "lut": encode_array(lut[:10], "raw")},
                {"width": 1024, "height": 1024,
                 "intrinsics": {"fx": 1, "fy": 1, "cx": 0, "cy": 0}}):  # > max_points
        with pytest.raises(ValueError):
            resolve_sensor(SensorMsg.model_validate(bad), LIMITS)


def test_depth_frame_to_upright_cloud() -> None:
    """A level camera 1.6 m above a floor, turned 90 degrees: the floor is at upright
    z = -1.6 whatever the heading, and the scene lies ahead (+y)."""
    sensor = Sensor.from_intrinsics(80, 60, 60.0, 60.0, 39.5, 29.5, depth_kind="planar",
                                    max_m=10.0)
    rows = np.arange(60)[:, None] - 29.5
    with np.errstate(divide="ignore"):
        z = np.where(rows > 0.5, 1.6 * 60.0 / rows, 0.0)  # planar depth of the floor
    depth = np.broadcast_to(np.round(z * 1000), (60, 80)).astype(np.uint16)
    # camera: OpenCV axes in a y-up world (x right, y down, z forward), then yawed 90 deg
    R_wc = rot_y(np.pi / 2) @ np.diag([1.0, -1.0, -1.0]) @ rot_y(np.pi)
    T_wc = make_T(R_wc, [3.0, 1.6, -2.0])
    msg = Frame.model_validate({"seq": 5, "t": 1.5, "depth": encode_array(depth, "png"),
                                "T_world_camera": T_to_list(T_wc)})
    prepared = decode_frame(check_frame(msg, sensor, UP, LIMITS), LIMITS)
    pts = prepared.points_upright
    assert len(pts) > 1000 and prepared.seq == 5 and prepared.t == 1.5
    np.testing.assert_allclose(pts[:, 2], -1.6, atol=0.01)
    assert (pts[:, 1] > 0).all()
    # and the world: the floor at world y = 0
    T_wu = prepared.T_world_upright
    np.testing.assert_allclose((pts @ T_wu[:3, :3].T + T_wu[:3, 3])[:, 1], 0.0, atol=0.01)
    np.testing.assert_allclose(T_wu[:3, :3][:, 2], UP, atol=1e-9)


def test_points_frame_in_a_z_up_world() -> None:
    """world_up need not be y: a z-up world (a ROS-like client)."""
    rng = np.random.default_rng(0)
    pts_c = (rng.uniform(-1, 1, (500, 3)) + [0, 0, 3]).astype(np.float32)
    T_wc = make_T(R_zup_from_yup() @ np.diag([1.0, -1.0, -1.0]) @ rot_y(np.pi), [0, 0, 1.5])
    msg = Frame.model_validate({"seq": 1, "t": 0.0, "points": encode_array(pts_c),
                                "T_world_camera": T_to_list(T_wc)})
    up = np.array([0.0, 0.0, 1.0])
    prepared = decode_frame(check_frame(msg, None, up, LIMITS), LIMITS)
    # the upright frame sits at the camera, z along world z: heights are world z - 1.5
    world = pts_c @ T_wc[:3, :3].T + T_wc[:3, 3]
    np.testing.assert_allclose(np.sort(prepared.points_upright[:, 2]),
                               np.sort(world[:, 2] - 1.5), atol=1e-5)


def test_frame_checks_need_no_decoding() -> None:
    ok = {"seq": 3, "t": 0.0, "T_world_camera": T_to_list(np.eye(4)),
          "points": encode_array(np.zeros((5, 3), np.float32))}

    def code(**change: object) -> ErrorCode:
        with pytest.raises(ProtocolError) as e:
            check_frame(Frame.model_validate({**ok, **change}), None, UP, LIMITS)
        assert e.value.seq == 3
        return e.value.code

    assert code(points=encode_array(np.zeros((0, 3), np.float32))) == ErrorCode.bad_frame
    assert code(T_map_base=[0.0] * 16) == ErrorCode.bad_frame
    assert code(points=None) == ErrorCode.bad_frame
    assert code(depth=encode_array(np.zeros((4, 4), np.uint16))) == ErrorCode.bad_frame  # no sensor
    assert code(points=dict(encode_array(np.zeros((5, 3), np.float32)), codec="rvl")) \
        == ErrorCode.bad_frame
    # corrupt compressed data is only found when decoding
    lazy = check_frame(Frame.model_validate(
        {**ok, "points": dict(encode_array(np.zeros((5, 3), np.float32)), codec="zstd",
                              data=b"junk")}), None, UP, LIMITS)
    with pytest.raises(ProtocolError, match="zstd"):
        decode_frame(lazy, LIMITS)
