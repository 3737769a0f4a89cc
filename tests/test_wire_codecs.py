"""robocal/wire/codecs.py: round trips, and decoders that refuse inconsistent or hostile input."""

from __future__ import annotations

import io

import numpy as np
import png
import pytest
import zstandard

from robocal.wire import codecs
from robocal.wire.codecs import CODECS, CodecError, decode_array, encode_array

LIMIT = 1 << 24


def depth_frame(h: int = 288, w: int = 320) -> np.ndarray:
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:h, 0:w]
    d = (1500 + 2 * x + y + rng.integers(0, 30, (h, w))).astype(np.uint16)
    d[rng.random((h, w)) < 0.05] = 0  # no-return pixels
    return d


def roundtrip(a: np.ndarray, codec: str) -> np.ndarray:
    m = encode_array(a, codec)
    assert m["dtype"] in ("uint16", "float32", "float16") and m["shape"] == list(a.shape)
    return decode_array(m["dtype"], m["shape"], m["codec"], m["data"], LIMIT)


@pytest.mark.parametrize("codec", ["raw", "zstd", "lz4", "png"])
def test_depth_round_trip(codec: str) -> None:
    d = depth_frame()
    out = roundtrip(d, codec)
    assert out.dtype == np.uint16 and np.array_equal(out, d)


@pytest.mark.parametrize("codec", ["raw", "zstd", "lz4"])
@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_points_and_lut_round_trip(codec: str, dtype: type) -> None:
    rng = np.random.default_rng(1)
    for shape in [(1000, 3), (0, 3), (4, 5, 2)]:
        a = rng.normal(size=shape).astype(dtype)
        out = roundtrip(a, codec)
        assert out.dtype == dtype and out.shape == shape and np.array_equal(out, a)


def test_big_endian_input_is_sent_little_endian() -> None:
    a = np.arange(6, dtype=">u2").reshape(2, 3)
    m = encode_array(a, "raw")
    assert m["data"] == np.arange(6, dtype="<u2").tobytes()


def test_png_from_another_encoder_with_filters() -> None:
    """What a headset app's PNG library writes (adaptive filters) decodes the same."""
    d = depth_frame(48, 64)
    buf = io.BytesIO()
    png.Writer(64, 48, greyscale=True, bitdepth=16).write(buf, d.tolist())
    assert np.array_equal(decode_array("uint16", [48, 64], "png", buf.getvalue(), LIMIT), d)
    try:
        from PIL import Image
    except ImportError:
        return
    buf = io.BytesIO()
    Image.fromarray(d).save(buf, format="PNG")
    assert np.array_equal(decode_array("uint16", [48, 64], "png", buf.getvalue(), LIMIT), d)


def test_refusals() -> None:
    d = depth_frame(8, 8)
    z = encode_array(d, "zstd")["data"]
    with pytest.raises(CodecError, match="unknown codec"):
        decode_array("uint16", [8, 8], "bzip9", b"", LIMIT)
    with pytest.raises(CodecError, match="unknown dtype"):
        decode_array("int64", [8, 8], "raw", b"", LIMIT)
    with pytest.raises(CodecError, match="bytes of data"):
        decode_array("uint16", [8, 9], "raw", d.tobytes(), LIMIT)
    with pytest.raises(CodecError, match="exceeds the limit"):
        decode_array("float32", [10**6, 3], "raw", b"", 1000)
    with pytest.raises(CodecError, match="negative"):
        decode_array("uint16", [-1, 8], "raw", b"", LIMIT)
    with pytest.raises(CodecError):  # declared content size does not match the shape
        decode_array("uint16", [4, 8], "zstd", z, LIMIT)
    with pytest.raises(CodecError, match="zstd"):
        decode_array("uint16", [8, 8], "zstd", b"\x28\xb5\x2f\xfd garbage", LIMIT)
    with pytest.raises(CodecError):
        decode_array("uint16", [8, 8], "lz4", b"not lz4", LIMIT)
    with pytest.raises(CodecError, match="PNG"):
        decode_array("uint16", [8, 8], "png", b"\x89PNG garbage", LIMIT)
    with pytest.raises(CodecError, match="shape says"):
        decode_array("uint16", [8, 4], "png", encode_array(d, "png")["data"], LIMIT)
    with pytest.raises(CodecError, match="carries"):
        decode_array("float32", [8, 8], "png", b"", LIMIT)
    with pytest.raises(CodecError, match="carries"):
        encode_array(d.astype(np.float32), "png")
    with pytest.raises(CodecError, match="dtype"):
        encode_array(d.astype(np.int32), "raw")


def test_decompression_bombs_are_refused() -> None:
    """A small message that would inflate beyond its declared shape is never inflated."""
    bomb = np.zeros(1 << 22, np.uint8).tobytes()  # 4 MiB of zeros: a few hundred bytes
    # zstd without a declared size: bounded by the shape's size
    z = zstandard.ZstdCompressor(write_content_size=False).compress(bomb)
    with pytest.raises(CodecError):
        decode_array("uint16", [8, 8], "zstd", z, LIMIT)
    z = zstandard.ZstdCompressor().compress(bomb)  # declared, and too big
    with pytest.raises(CodecError, match="holds"):
        decode_array("uint16", [8, 8], "zstd", z, LIMIT)
    import lz4.frame

    with pytest.raises(CodecError):
        decode_array("uint16", [8, 8], "lz4", lz4.frame.compress(bomb), LIMIT)


def test_a_codec_is_one_register_call() -> None:
    """How a codec is added (rvl was): an encoder, a decoder, one call."""
    codecs.register("reverse", lambda a: a.tobytes()[::-1],
                    lambda data, dt, shape: np.frombuffer(data[::-1], dt).reshape(shape),
                    dtypes={"uint16"})
    try:
        d = depth_frame(4, 4)
        assert np.array_equal(roundtrip(d, "reverse"), d)
    finally:
        del CODECS["reverse"]
