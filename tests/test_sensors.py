import numpy as np
import pytest

from robocal.geometry.sensors import PRESETS, Sensor, depth_to_points, lut_from_intrinsics


def reference_points(depth, lut, unit, kind, min_m, max_m):
    """Independent per-pixel loop, written straight from ROBOT.md."""
    out = []
    h, w = depth.shape
    for r in range(h):
        for c in range(w):
            raw = int(depth[r, c])
            u, v = float(lut[r, c, 0]), float(lut[r, c, 1])
            if raw == 0 or not (np.isfinite(u) and np.isfinite(v)):
                continue
            d = raw * unit
            if d < min_m or d > max_m:
                continue
            z = d / np.sqrt(u * u + v * v + 1) if kind == "radial" else d
            out.append((u * z, v * z, z))
    return np.array(out, dtype=np.float64).reshape(-1, 3)


@pytest.fixture
def frame():
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 6000, size=(12, 16)).astype(np.uint16)
    depth[0, :4] = 0  # no return
    depth[1, 0] = 300  # below min_m
    depth[1, 1] = 5000  # beyond max_m
    return depth


@pytest.mark.parametrize("kind", ["radial", "planar"])
@pytest.mark.parametrize("lut_kind", ["intrinsics", "distorted", "nan"])
def test_depth_to_points_matches_per_pixel_reference(frame, kind, lut_kind):
    h, w = frame.shape
    k1 = 0.0 if lut_kind == "intrinsics" else 0.1
    lut = lut_from_intrinsics(w, h, 10.0, 11.0, 7.2, 5.9, k1=k1)
    if lut_kind == "nan":
        lut[3:5, 2:6] = np.nan  # pixels with unknown rays
    got = depth_to_points(frame, lut, depth_unit_m=0.001, depth_kind=kind, min_m=0.4, max_m=4.0)
    want = reference_points(frame, lut, 0.001, kind, 0.4, 4.0)
    assert got.dtype == np.float32
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_unit_scale_and_range_in_metres():
    lut = lut_from_intrinsics(2, 1, 1.0, 1.0, 0.5, 0.0)
    depth = np.array([[25, 250]], dtype=np.uint16)  # 0.25 m and 2.5 m in centimetres
    pts = depth_to_points(depth, lut, depth_unit_m=0.01, depth_kind="planar", min_m=0.4,
                          max_m=4.0)
    np.testing.assert_allclose(pts, [[0.5 * 2.5, 0.0, 2.5]], rtol=1e-6)


def test_radial_depth_is_distance_along_the_ray():
    lut = lut_from_intrinsics(5, 5, 2.0, 2.0, 2.0, 2.0, k1=0.05)
    depth = np.full((5, 5), 2000, dtype=np.uint16)
    pts = depth_to_points(depth, lut)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 2.0, rtol=1e-6)


def test_shape_mismatch_is_a_clear_error():
    lut = lut_from_intrinsics(4, 3, 1.0, 1.0, 1.5, 1.0)
    with pytest.raises(ValueError, match="do not match"):
        depth_to_points(np.zeros((4, 3), np.uint16), lut)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_have_their_resolution_and_a_centred_lut(name):
    s = Sensor.from_preset(name)
    assert s.lut.shape == (PRESETS[name]["height"], PRESETS[name]["width"], 2)
    # The optical axis sits in the middle of the image; distortion widens the corners.
    assert np.abs(s.lut.mean(axis=(0, 1))).max() < 1e-4
    pinhole = lut_from_intrinsics(s.width, s.height, PRESETS[name]["fx"], PRESETS[name]["fy"],
                                  (s.width - 1) / 2, (s.height - 1) / 2)
    assert abs(s.lut[0, 0, 0]) > abs(pinhole[0, 0, 0])


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(ValueError, match="hl2_longthrow"):
        Sensor.from_preset("kinect")
