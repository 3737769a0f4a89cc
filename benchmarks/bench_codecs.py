"""Codec study: bytes per frame and encode + decode time of every depth codec.

Usage:
    python benchmarks/bench_codecs.py [--frames 20] [--repeat 3] [--json OUT]

Renders ``--frames`` frames each of HoloLens 2 long throw (320 x 288, 5 Hz) and AHAT
(512 x 512, 45 Hz) with the simulated headset's live renderer (client_sim/render.py: a walk
around the driving robot, time-of-flight artefacts included), then for each codec of
robocal/wire/codecs.py measures, per frame, the encoded size and the time ``encode_array`` and
``decode_array`` take (what the client and the server run), the best of ``--repeat`` runs.
Times are the calling thread's CPU time (``time.thread_time``), so another process on the
machine does not inflate them; wall time is reported beside it.

Baseline: the frame as a float32 camera-frame point cloud (``points``), what the seed
paper's pipeline sent: the valid pixels unprojected on the headset (counted in its encode
time) and sent raw.

Prints a Markdown table (medians over the frames) and the bandwidth each codec needs at the
sensor's rate.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CODECS = ["raw", "zstd", "lz4", "png", "rvl"]


def render(sensor: str, n: int, seed: int) -> tuple[list[np.ndarray], Any, float]:
    from robocal.client_sim.render import LiveRenderer, RenderSpec

    spec = RenderSpec(seed=seed, n_frames=n, sensor=sensor)
    scenario, sens, profile = spec.make()
    r = LiveRenderer(scenario, sens, profile, spec.cfg, seed)
    t = time.perf_counter()
    frames = [r.frame(k).depth for k in range(n)]
    return frames, sens, (time.perf_counter() - t) / n


def timed(fn: Any, repeat: int) -> tuple[Any, float, float]:
    """(result, best CPU seconds, best wall seconds) of ``fn()``."""
    best_cpu = best_wall = float("inf")
    out = None
    for _ in range(repeat):
        c, w = time.thread_time(), time.perf_counter()
        out = fn()
        best_cpu = min(best_cpu, time.thread_time() - c)
        best_wall = min(best_wall, time.perf_counter() - w)
    return out, best_cpu, best_wall


def measure(frames: list[np.ndarray], sensor: Any, repeat: int) -> dict[str, dict[str, float]]:
    from robocal.wire.codecs import decode_array, encode_array

    limit = 1 << 26
    rows: dict[str, dict[str, list[float]]] = {}
    for codec in [*CODECS, "points"]:
        acc: dict[str, list[float]] = {k: [] for k in ("bytes", "enc_cpu", "enc_wall",
                                                       "dec_cpu", "dec_wall", "valid")}
        for d in frames:
            if codec == "points":
                m, ec, ew = timed(lambda d=d: encode_array(sensor.points(d), "raw"), repeat)
            else:
                m, ec, ew = timed(lambda d=d, c=codec: encode_array(d, c), repeat)
            out, dc, dw = timed(lambda m=m: decode_array(m["dtype"], m["shape"], m["codec"],
                                                         m["data"], limit), repeat)
            if codec != "points":
                assert np.array_equal(out, d), codec  # lossless, every one
            acc["bytes"].append(len(m["data"]))
            acc["enc_cpu"].append(ec * 1e3)
            acc["enc_wall"].append(ew * 1e3)
            acc["dec_cpu"].append(dc * 1e3)
            acc["dec_wall"].append(dw * 1e3)
            acc["valid"].append(float((d > 0).mean()))
        rows[codec] = acc
    return {c: {k: float(np.median(v)) for k, v in acc.items()} for c, acc in rows.items()}


def unproject_ms(frames: list[np.ndarray], sensor: Any, repeat: int) -> float:
    """Depth -> points (what the server does after decoding any depth codec)."""
    return float(np.median([timed(lambda d=d: sensor.points(d), repeat)[1] * 1e3
                            for d in frames]))


def table(name: str, rate: float, res: dict[str, dict[str, float]], raw_bytes: int) -> str:
    lines = [f"{name} at {rate:g} Hz:", "",
             "| codec | bytes/frame | ratio | encode ms (CPU) | decode ms (CPU) "
             "| encode + decode ms | Mbit/s at the sensor rate |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for codec, r in res.items():
        label = "points (float32 N x 3, baseline)" if codec == "points" else codec
        mbit = r["bytes"] * 8 * rate / 1e6
        ratio = raw_bytes / r["bytes"] if r["bytes"] else float("inf")
        lines.append(f"| {label} | {r['bytes'] / 1e3:.1f} kB | {ratio:.2f} "
                     f"| {r['enc_cpu']:.2f} | {r['dec_cpu']:.2f} | "
                     f"{r['enc_cpu'] + r['dec_cpu']:.2f} | {mbit:.1f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    report: dict[str, Any] = {"machine": f"{platform.machine()}, {platform.processor() or '?'}",
                              "python": platform.python_version(), "frames": args.frames,
                              "repeat": args.repeat, "sensors": {}}
    for sensor in ("hl2_longthrow", "hl2_ahat"):
        frames, sens, render_s = render(sensor, args.frames, args.seed)
        res = measure(frames, sens, args.repeat)
        raw = frames[0].nbytes
        rate = sens.rate_hz
        report["sensors"][sensor] = {"rate_hz": rate, "raw_bytes": raw,
                                     "render_s_per_frame": render_s,
                                     "unproject_ms": unproject_ms(frames, sens, args.repeat),
                                     "codecs": res}
        print(table(f"{sensor} ({sens.width} x {sens.height}, {args.frames} frames, "
                    f"{res['raw']['valid'] * 100:.0f}% valid pixels)", rate, res, raw))
        print(f"\nunprojection (depth -> points, server side for depth codecs): "
              f"{report['sensors'][sensor]['unproject_ms']:.2f} ms; rendering "
              f"{render_s:.2f} s/frame\n")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
