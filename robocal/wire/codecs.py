"""Array codecs of the wire protocol: encode (clients) and decode (the server).

An array on the wire is ``{"dtype", "shape", "codec", "data"}``, little-endian, C order
(PROTOCOL.md). Each codec is one entry of ``CODECS``; adding one is writing its encoder and
decoder and calling ``register`` (as ``rvl`` was). Clients build messages with ``encode_array``:

    from robocal.wire.codecs import encode_array
    msg = {"type": "frame", "seq": 0, "t": 0.0, "depth": encode_array(depth, "zstd"), ...}

Decoders never trust the sender: the output size is fixed by dtype and shape before any
decompression, and a decompressor is never allowed to produce more than that (no
decompression bombs), so memory per message stays bounded.
"""

from __future__ import annotations

import io
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import lz4.frame
import numpy as np
import png
import zstandard
from numba import njit

# Wire dtype names -> little-endian numpy dtypes.
DTYPES: dict[str, np.dtype] = {
    "uint16": np.dtype("<u2"),
    "float32": np.dtype("<f4"),
    "float16": np.dtype("<f2"),
}


# numpy's limit on an array's dimensions (64 since numpy 2; 32 before): more is refused.
MAX_NDIM = 32


class CodecError(ValueError):
    """An array that cannot be decoded as described (the caller maps it to a protocol error)."""


@dataclass(frozen=True)
class Codec:
    name: str
    encode: Callable[[np.ndarray], bytes]  # C-contiguous little-endian array -> bytes
    # (data, dtype, shape) -> array of exactly that dtype and shape; raises CodecError.
    decode: Callable[[bytes, np.dtype, tuple[int, ...]], np.ndarray]
    dtypes: frozenset[str] | None = None  # None: any wire dtype


CODECS: dict[str, Codec] = {}


def register(name: str, encode: Callable[[np.ndarray], bytes],
             decode: Callable[[bytes, np.dtype, tuple[int, ...]], np.ndarray],
             dtypes: set[str] | None = None) -> None:
    CODECS[name] = Codec(name, encode, decode, frozenset(dtypes) if dtypes else None)


def _expected_nbytes(dtype: np.dtype, shape: tuple[int, ...]) -> int:
    return math.prod(shape) * dtype.itemsize


def _from_bytes(buf: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    n = _expected_nbytes(dtype, shape)
    if len(buf) != n:
        raise CodecError(f"{len(buf)} bytes of data, {n} expected for {dtype.name} {list(shape)}")
    return np.frombuffer(buf, dtype=dtype).reshape(shape)


# raw ---------------------------------------------------------------------------------------


def _raw_encode(a: np.ndarray) -> bytes:
    return a.tobytes()


def _raw_decode(data: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    return _from_bytes(data, dtype, shape)


# zstd --------------------------------------------------------------------------------------


def _zstd_encode(a: np.ndarray, level: int = 3) -> bytes:
    # write_content_size: the decoder checks the declared size before allocating.
    return zstandard.ZstdCompressor(level=level, write_content_size=True).compress(a.tobytes())


def _zstd_decode(data: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    n = _expected_nbytes(dtype, shape)
    try:
        declared = zstandard.frame_content_size(data)
        if declared not in (-1, n):  # -1: not declared; max_output_size bounds it then
            raise CodecError(f"zstd frame holds {declared} bytes, {n} expected")
        # A fresh decompressor per call: they are not thread-safe and cost microseconds.
        out = zstandard.ZstdDecompressor().decompress(data, max_output_size=max(n, 1))
    except zstandard.ZstdError as e:
        raise CodecError(f"bad zstd data: {e}") from e
    return _from_bytes(out, dtype, shape)


# lz4 (frame format, as the lz4 command line and lz4.frame write it) ------------------------


def _lz4_encode(a: np.ndarray) -> bytes:
    return lz4.frame.compress(a.tobytes(), store_size=True)


def _lz4_decode(data: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    n = _expected_nbytes(dtype, shape)
    try:
        dec = lz4.frame.LZ4FrameDecompressor()
        out = dec.decompress(data, max_length=n + 1)  # one byte more reveals an oversized one
    except RuntimeError as e:  # lz4 reports corrupt input as RuntimeError
        raise CodecError(f"bad lz4 data: {e}") from e
    if len(out) == n and not dec.eof:
        raise CodecError("lz4 frame is truncated or holds more than the shape")
    return _from_bytes(out, dtype, shape)


# png (16-bit greyscale depth) --------------------------------------------------------------

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_encode(a: np.ndarray) -> bytes:
    if a.ndim != 2 or a.dtype != np.uint16:
        raise CodecError("png carries 16-bit single-channel (uint16 H x W) images only")
    if a.size == 0:  # PNG has no empty image (its header forbids a zero width or height)
        raise CodecError(f"png cannot carry an empty {a.shape[0]} x {a.shape[1]} image")
    buf = io.BytesIO()
    png.Writer(a.shape[1], a.shape[0], greyscale=True, bitdepth=16).write(buf, a.tolist())
    return buf.getvalue()


def png_shape(data: bytes) -> tuple[int, int]:
    """(height, width) of a PNG image, from its header alone."""
    width, height, _, _ = _png_header(data)
    return height, width


def _png_header(data: bytes) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the IHDR chunk, which PNG puts first."""
    if len(data) < 33 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise CodecError("not a PNG image")
    width, height, bitdepth, colour = struct.unpack(">IIBB", data[16:26])
    return width, height, bitdepth, colour


def _png_decode(data: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    if len(shape) != 2:
        raise CodecError(f"png decodes to H x W, shape says {list(shape)}")
    width, height, bitdepth, colour = _png_header(data)
    # Checked before decompressing anything: the header alone fixes the output size.
    if (height, width) != shape:
        raise CodecError(f"png is {height} x {width}, shape says {list(shape)}")
    if bitdepth != 16 or colour != 0:
        raise CodecError(f"png must be 16-bit greyscale, got bit depth {bitdepth}, "
                         f"colour type {colour}")
    try:
        out = _png_decode_pillow(data)
        if out is None:
            _, _, rows, _ = png.Reader(bytes=data).read()
            out = np.vstack([np.asarray(r, dtype=np.uint16) for r in rows])
    except CodecError:
        raise
    except Exception as e:  # both decoders raise a zoo of types on bad input
        raise CodecError(f"bad png data: {e}") from e
    if out.shape != shape:
        raise CodecError(f"png decoded to {list(out.shape)}, shape says {list(shape)}")
    return out.astype(dtype, copy=False)


def _png_decode_pillow(data: bytes) -> np.ndarray | None:
    """Pillow decodes in C with the GIL released (~20x pypng on filtered images); None if
    it is missing or reads the image in a mode other than 16-bit greyscale."""
    try:
        from PIL import Image
    except ImportError:
        return None
    with Image.open(io.BytesIO(data)) as im:
        if im.mode not in ("I;16", "I;16B"):
            return None
        return np.asarray(im, dtype=np.uint16)


# rvl ---------------------------------------------------------------------------------------
# RVL: lossless depth-image coding (A. D. Wilson, "Fast Lossless Depth Image Compression",
# ISS 2017).
#
# The image is read in raster order as alternating runs: a run of zeros (no return), then a run
# of non-zero pixels. Each run length, and each non-zero pixel's difference from the previous
# non-zero pixel (zig-zag mapped to a non-negative integer), is written as a variable-length
# code of 4-bit nibbles: 3 bits of value, the high bit set when more nibbles follow. Eight
# nibbles make one 32-bit word, first nibble in the high bits; the words go on the wire
# little-endian (``<u4``), as Wilson's reference writes them from an ``int*`` on x86.
#
# Depth is smooth where it is not zero, so most differences take one or two nibbles: in one
# pass with no entropy coder, a long-throw frame shrinks to a third of its size, a third
# smaller than zstd makes it, at about zstd's CPU time (docs/benchmarks.md, "Codecs").
# Unlike the reference (signed 16-bit), values are unsigned: the full uint16 range
# round-trips, and the bytes are the reference's for values below 32768 (tested).
#
# The decoder trusts nothing: the output size comes from the shape, a run that would pass the
# end of the image, a code longer than any valid one, a non-zero pixel that decodes to 0 or
# out of range, a truncated stream or trailing words all fail with a negative status.

# Numba's on-disk cache: the first process compiles (about a second), later ones load.
_RVL_JIT = {"cache": True, "nogil": True}

# Longest valid code: a zig-zag difference of uint16 values is < 2^17 (6 nibbles); a run
# length up to 2^31 needs 11. Anything longer is corrupt.
_RVL_MAX_NIBBLES = 11

# Decoder status codes.
_RVL_OK, _RVL_TRUNCATED, _RVL_RUN_OVERFLOW, _RVL_BAD_CODE, _RVL_BAD_VALUE, _RVL_TRAILING = (
    0, -1, -2, -3, -4, -5)
_RVL_STATUS = {
    _RVL_TRUNCATED: "the stream ends inside the image",
    _RVL_RUN_OVERFLOW: "a run passes the end of the image",
    _RVL_BAD_CODE: "a variable-length code is too long",
    _RVL_BAD_VALUE: "a non-zero pixel decodes to 0 or beyond 65535",
    _RVL_TRAILING: "words follow the end of the image",
}


def rvl_max_words(n_pixels: int) -> int:
    """An upper bound on the encoded size of ``n_pixels``, in 32-bit words.

    Each pixel costs at most 6 nibbles (its difference) plus, when it starts a run, two run
    lengths of at most 11 nibbles each; one more word for the final partial word.
    """
    return (n_pixels * (6 + 2 * _RVL_MAX_NIBBLES) + 2 * _RVL_MAX_NIBBLES) // 8 + 2


@njit(**_RVL_JIT)
def _rvl_encode_words(src: np.ndarray, out: np.ndarray) -> int:
    """uint16 pixels (flat) -> words in ``out``; returns the number of words written."""
    n = src.shape[0]
    word = 0  # int64 arithmetic: numba widens uint32 shifts, so mask explicitly
    nibbles = 0
    w = 0
    i = 0
    previous = 0
    while i < n:
        zeros = 0
        while i < n and src[i] == 0:
            i += 1
            zeros += 1
        nonzeros = 0
        j = i
        while j < n and src[j] != 0:
            j += 1
            nonzeros += 1
        # The run lengths, then the run's differences: three loops over one VLE writer,
        # written out inline (numba inlines closures poorly and this is the hot path).
        for k in range(nonzeros + 2):
            if k == 0:
                value = zeros
            elif k == 1:
                value = nonzeros
            else:
                current = np.int64(src[i])
                i += 1
                delta = current - previous
                previous = current
                value = (delta << 1) ^ (delta >> 63)  # zig-zag: 0, -1, 1, -2 -> 0, 1, 2, 3
            while True:
                nib = value & 7
                value >>= 3
                if value:
                    nib |= 8
                word = ((word << 4) | nib) & 0xFFFFFFFF
                nibbles += 1
                if nibbles == 8:
                    out[w] = word
                    w += 1
                    nibbles = 0
                    word = 0
                if not value:
                    break
    if nibbles:
        out[w] = (word << (4 * (8 - nibbles))) & 0xFFFFFFFF
        w += 1
    return w


@njit(**_RVL_JIT)
def _rvl_read_vle(words: np.ndarray, w: int, word: int, left: int
                  ) -> tuple[int, int, int, int, int]:
    """One variable-length value (3 bits a nibble, high bit: more follow) from the stream.

    Returns (status, value, w, word, left): the reader's state goes in and comes out, so the
    run lengths and the pixel deltas share one reader.
    """
    value = 0
    shift = 0
    for _ in range(_RVL_MAX_NIBBLES + 1):
        if left == 0:
            if w >= words.shape[0]:
                return _RVL_TRUNCATED, 0, w, word, left
            word = np.int64(words[w])
            w += 1
            left = 8
        left -= 1
        nib = (word >> (4 * left)) & 15
        value |= (nib & 7) << shift
        shift += 3
        if not nib & 8:
            return _RVL_OK, value, w, word, left
    return _RVL_BAD_CODE, 0, w, word, left


@njit(**_RVL_JIT)
def _rvl_decode_words(words: np.ndarray, out: np.ndarray) -> int:
    """Words -> uint16 pixels into ``out`` (pre-zeroed, flat); returns a status code."""
    n = out.shape[0]
    w = 0  # next word to load
    word = np.int64(0)
    left = 0  # nibbles of ``word`` not read yet; the next one is at bits 4*left-4 ...
    pos = 0
    previous = 0
    while pos < n:
        for k in range(2):
            # A run length (k = 0: zeros, k = 1: non-zeros), then the run's pixels.
            status, value, w, word, left = _rvl_read_vle(words, w, word, left)
            if status != _RVL_OK:
                return status
            if value > n - pos:
                return _RVL_RUN_OVERFLOW
            if k == 0:
                pos += value
                continue
            for _i in range(value):
                status, v, w, word, left = _rvl_read_vle(words, w, word, left)
                if status != _RVL_OK:
                    return status
                current = previous + ((v >> 1) ^ -(v & 1))
                if current < 1 or current > 65535:
                    return _RVL_BAD_VALUE
                out[pos] = current
                pos += 1
                previous = current
    if w != words.shape[0]:
        return _RVL_TRAILING
    return _RVL_OK


def _rvl_encode(a: np.ndarray) -> bytes:
    if a.dtype != np.uint16:
        raise CodecError("rvl carries uint16 depth only")
    flat = a.reshape(-1)
    out = np.empty(rvl_max_words(flat.size), dtype=np.uint32)
    n = _rvl_encode_words(flat, out)
    return out[:n].astype("<u4", copy=False).tobytes()


def _rvl_decode(data: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    n = math.prod(shape)
    if len(data) % 4:
        raise CodecError(f"rvl data of {len(data)} bytes is not a whole number of 32-bit words")
    # A valid stream of n pixels is never longer than this: refuse before any work.
    if len(data) > 4 * rvl_max_words(n):
        raise CodecError(f"rvl data of {len(data)} bytes is too long for {n} pixels")
    words = np.frombuffer(data, dtype="<u4").astype(np.uint32, copy=False)
    out = np.zeros(n, dtype=np.uint16)
    status = _rvl_decode_words(words, out)
    if status != _RVL_OK:
        raise CodecError(f"bad rvl data: {_RVL_STATUS[status]}")
    return out.reshape(shape).astype(dtype, copy=False)


register("raw", _raw_encode, _raw_decode)
register("zstd", _zstd_encode, _zstd_decode)
register("lz4", _lz4_encode, _lz4_decode)
register("png", _png_encode, _png_decode, dtypes={"uint16"})
register("rvl", _rvl_encode, _rvl_decode, dtypes={"uint16"})


# Public API ----------------------------------------------------------------------------------


def dtype_name(a: np.ndarray) -> str:
    for name, dt in DTYPES.items():
        if a.dtype.kind == dt.kind and a.dtype.itemsize == dt.itemsize:  # any byte order
            return name
    raise CodecError(f"dtype {a.dtype} is not one of {sorted(DTYPES)}")


def encode_array(a: np.ndarray, codec: str = "raw") -> dict[str, Any]:
    """An array -> the protocol's Array map (bytes ``data``; a JSON client base64s it)."""
    if codec not in CODECS:
        raise CodecError(f"unknown codec {codec!r}; known: {sorted(CODECS)}")
    name = dtype_name(a)
    a = np.ascontiguousarray(a, dtype=DTYPES[name])
    c = CODECS[codec]
    if c.dtypes is not None and name not in c.dtypes:
        raise CodecError(f"codec {codec} carries {sorted(c.dtypes)}, not {name}")
    return {"dtype": name, "shape": list(a.shape), "codec": codec, "data": c.encode(a)}


def decode_array(dtype: str, shape: list[int] | tuple[int, ...], codec: str, data: bytes,
                 max_bytes: int) -> np.ndarray:
    """The protocol's Array fields -> a read-only array of that dtype and shape.

    ``max_bytes`` bounds the decoded size; raises CodecError on anything inconsistent.
    """
    if dtype not in DTYPES:
        raise CodecError(f"unknown dtype {dtype!r}; known: {sorted(DTYPES)}")
    if codec not in CODECS:
        raise CodecError(f"unknown codec {codec!r}; known: {sorted(CODECS)}")
    c = CODECS[codec]
    if c.dtypes is not None and dtype not in c.dtypes:
        raise CodecError(f"codec {codec} carries {sorted(c.dtypes)}, not {dtype}")
    shp = tuple(int(s) for s in shape)
    if any(s < 0 for s in shp):
        raise CodecError(f"negative size in shape {list(shp)}")
    if len(shp) > MAX_NDIM:
        raise CodecError(f"{len(shp)} dimensions, at most {MAX_NDIM}")
    dt = DTYPES[dtype]
    n = _expected_nbytes(dt, shp)
    if n > max_bytes:
        raise CodecError(f"array of {n} bytes exceeds the limit of {max_bytes}")
    # A zero dimension makes any shape hold 0 bytes, but numpy still refuses one whose other
    # dimensions multiply past its index range ([0, 2**31, 2**31]): bound those too.
    if _expected_nbytes(dt, tuple(s for s in shp if s)) > max_bytes:
        raise CodecError(f"shape {list(shp)} exceeds the limit of {max_bytes} bytes")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError("array data must be bytes (base64 in JSON)")
    return c.decode(bytes(data), dt, shp)
