"""Build a POST /v1/predict JSON body from a file, for curl.

    python -m robocal.server.predict_body cloud.npy > frame.json    # (N,3) float32, camera frame
    python -m robocal.server.predict_body depth.npy --preset hl2_longthrow --codec png > frame.json
    curl -s -H 'Content-Type: application/json' --data @frame.json localhost:8000/v1/predict

A ``.npy`` of shape (N, 3) is sent as ``points``; a 2-D uint16 one (or a 16-bit PNG) as
``depth``, which needs ``--preset`` or ``--intrinsics fx,fy,cx,cy``. Without
``--T-world-camera`` the world is the camera frame (and up is the camera's -y).
"""

from __future__ import annotations

import argparse
import base64
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from robocal.wire.codecs import CODECS, encode_array


def json_array(a: np.ndarray, codec: str = "raw") -> dict[str, Any]:
    """An array as the protocol's Array in JSON: ``data`` in base64."""
    m = encode_array(a, codec)
    m["data"] = base64.b64encode(m["data"]).decode("ascii")
    return m


def predict_body(array: np.ndarray, codec: str = "raw", sensor: dict[str, Any] | None = None,
                 T_world_camera: list[float] | None = None,
                 world_up: list[float] | None = None, seq: int = 0, t: float = 0.0
                 ) -> dict[str, Any]:
    body: dict[str, Any] = {"seq": seq, "t": t}
    if array.ndim == 2 and array.shape[1] == 3 and array.dtype != np.uint16:
        body["points"] = json_array(array.astype(np.float32), codec)
    else:
        body["depth"] = json_array(array.astype(np.uint16), codec)
    if sensor is not None:
        body["sensor"] = sensor
    if T_world_camera is not None:
        body["T_world_camera"] = T_world_camera
    if world_up is not None:
        body["world_up"] = world_up
    return body


def _load(path: Path) -> np.ndarray:
    if path.suffix == ".png":
        from robocal.wire.codecs import decode_array, png_shape

        data = path.read_bytes()
        h, w = png_shape(data)
        return decode_array("uint16", [h, w], "png", data, w * h * 2)
    return np.load(path)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("file", type=Path, help=".npy points (N,3) or depth (H,W); or a .png")
    ap.add_argument("--codec", default="raw", choices=sorted(CODECS))
    ap.add_argument("--preset", default=None, help="sensor preset, for depth")
    ap.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy for depth")
    ap.add_argument("--T-world-camera", default=None, help="16 numbers, row-major, commas")
    ap.add_argument("--world-up", default=None, help="3 numbers, commas")
    args = ap.parse_args(argv)
    a = _load(args.file)
    sensor = None
    if args.preset:
        sensor = {"preset": args.preset}
    elif args.intrinsics:
        fx, fy, cx, cy = (float(v) for v in args.intrinsics.split(","))
        sensor = {"width": a.shape[1], "height": a.shape[0],
                  "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy}}
    floats = (lambda s: [float(v) for v in s.split(",")] if s else None)  # noqa: E731
    json.dump(predict_body(a, args.codec, sensor, floats(args.T_world_camera),
                           floats(args.world_up)), sys.stdout)


if __name__ == "__main__":
    main()
