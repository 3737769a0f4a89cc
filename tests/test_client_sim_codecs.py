"""The rvl codec (robocal/wire/codecs.py): Wilson's format, round trips, and hostile input."""

from __future__ import annotations

import numpy as np
import pytest

from robocal.wire.codecs import CODECS, CodecError, decode_array, encode_array

LIMIT = 1 << 24


def wilson_rvl(pixels: np.ndarray) -> bytes:
    """A line-by-line Python transcription of Wilson's CompressRVL (ISS 2017, Fig. 1)."""
    words: list[int] = []
    state = {"word": 0, "nibbles": 0}

    def vle(value: int) -> None:
        while True:
            nibble = value & 0x7
            value >>= 3
            if value:
                nibble |= 0x8
            state["word"] = ((state["word"] << 4) | nibble) & 0xFFFFFFFF
            state["nibbles"] += 1
            if state["nibbles"] == 8:
                words.append(state["word"])
                state["word"], state["nibbles"] = 0, 0
            if not value:
                break

    src = [int(x) for x in pixels.reshape(-1)]
    i, previous, n = 0, 0, len(src)
    while i != n:
        zeros = 0
        while i != n and src[i] == 0:
            i, zeros = i + 1, zeros + 1
        vle(zeros)
        nonzeros, j = 0, i
        while j != n and src[j]:
            j, nonzeros = j + 1, nonzeros + 1
        vle(nonzeros)
        for _ in range(nonzeros):
            current = src[i]
            i += 1
            delta = current - previous
            vle((delta << 1) ^ (delta >> 31))
            previous = current
    if state["nibbles"]:
        words.append((state["word"] << 4 * (8 - state["nibbles"])) & 0xFFFFFFFF)
    return np.asarray(words, dtype="<u4").tobytes()


def depth_like(h: int = 288, w: int = 320, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    d = (1500 + 3 * x + 2 * y + rng.normal(0, 4, (h, w))).astype(np.uint16)
    d[rng.random((h, w)) < 0.03] = 0  # dropouts
    d[:40] = 0  # no return above the horizon
    d[100:120, 50:90] = 4000  # a depth edge
    return d


def roundtrip(a: np.ndarray) -> np.ndarray:
    m = encode_array(a, "rvl")
    assert m["codec"] == "rvl" and m["dtype"] == "uint16" and m["shape"] == list(a.shape)
    return decode_array(m["dtype"], m["shape"], m["codec"], m["data"], LIMIT)


def test_rvl_is_registered_for_depth_only() -> None:
    assert "rvl" in CODECS and CODECS["rvl"].dtypes == frozenset({"uint16"})
    with pytest.raises(CodecError):
        encode_array(np.zeros((4, 4), np.float32), "rvl")


def test_rvl_matches_wilsons_reference_bytes() -> None:
    d = depth_like(36, 40)
    assert encode_array(d, "rvl")["data"] == wilson_rvl(d)


@pytest.mark.parametrize("case", ["depth", "zeros", "full", "extremes", "single", "empty",
                                  "random"])
def test_rvl_round_trips(case: str) -> None:
    rng = np.random.default_rng(1)
    a = {
        "depth": depth_like(),
        "zeros": np.zeros((288, 320), np.uint16),
        "full": np.full((7, 9), 65535, np.uint16),
        # Jumps across the whole range: the largest zig-zag codes (6 nibbles).
        "extremes": np.tile(np.array([1, 65535, 0, 65535, 1, 0, 0], np.uint16), (5, 3)),
        "single": np.array([[513]], np.uint16),
        "empty": np.zeros((0, 5), np.uint16),
        "random": rng.integers(0, 65536, (64, 48)).astype(np.uint16),
    }[case]
    out = roundtrip(a)
    assert out.dtype == np.uint16 and out.shape == a.shape and np.array_equal(out, a)


def test_rvl_compresses_depth_below_zstd() -> None:
    d = depth_like()
    assert len(encode_array(d, "rvl")["data"]) < len(encode_array(d, "zstd")["data"])


@pytest.mark.parametrize("mutate", ["truncated", "trailing", "odd_length", "long_code",
                                    "run_past_end", "zero_pixel", "too_long"])
def test_rvl_refuses_inconsistent_data(mutate: str) -> None:
    d = depth_like(16, 16)
    data = encode_array(d, "rvl")["data"]
    bad = {
        "truncated": data[: len(data) // 2 // 4 * 4],
        "trailing": data + b"\x00\x00\x00\x00",
        "odd_length": data[:-1],
        "long_code": b"\xff\xff\xff\xff" * 4,  # continuation bits forever
        # 0 zeros, then a run of 0o777 = 511 non-zeros: more than the 256 pixels.
        "run_past_end": np.array([0x0FF70000], "<u4").tobytes(),
        # A run of 1 non-zero whose difference is 0: a non-zero pixel decoding to 0.
        "zero_pixel": np.array([0x01000000], "<u4").tobytes(),
        "too_long": b"\x00" * (4 * 100_000),
    }[mutate]
    with pytest.raises(CodecError):
        decode_array("uint16", [16, 16], "rvl", bad, LIMIT)
