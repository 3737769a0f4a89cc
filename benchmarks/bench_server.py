"""Load benchmark of the server: N sessions streaming HL2 long-throw depth at a rate.

Usage:
    python benchmarks/bench_server.py [--checkpoint PATH | --random cpu] [--sessions 1,8]
        [--seconds 30] [--rate 5] [--max-batch N] [--data DIR] [--json OUT]

Starts a real ``robocal serve`` subprocess (so the clients do not share its interpreter),
then for each session count runs that many WebSocket sessions at ``--rate`` Hz for
``--seconds``, each sending zstd-compressed depth frames of a synthetic sequence with
T_map_base (so calibration runs too). Reports, per run, the server-side timings of the
answered frames (``timing`` of each result: p50/p95 of total_ms, decode, queue, detect),
frames sent/answered/dropped, errors, the spread of answers across sessions, the longest
gap any session waited for an answer, and the server's resident memory at start and end.

Without --checkpoint the shipped weights are used; ``--random cpu`` serves a random-init
model of the ``cpu`` config instead (same compute as the trained one; meaningless answers).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
from websockets.asyncio.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def frames(data: Path | None, tmp: Path) -> list[dict[str, Any]]:
    """Protocol frame messages (without seq) of a synthetic sequence, encoded once."""
    from robocal.geometry.transforms import T_to_list
    from robocal.model.dataset import Dataset
    from robocal.model.synth import SynthConfig, generate
    from robocal.wire.codecs import encode_array

    if data is None:
        data = tmp / "seq"
        generate(data, 20, seed=3, cfg=SynthConfig(frames_per_sequence=20, p_robot_absent=0.0))
    ds = Dataset(data)
    out = []
    for i in range(min(len(ds), 20)):
        f = ds.frame(i)
        m = {"type": "frame", "t": f.t, "depth": encode_array(f.depth, "zstd"),
             "T_world_camera": T_to_list(f.T_world_camera)}
        if f.T_map_base is not None:
            m["T_map_base"] = T_to_list(f.T_map_base)
        out.append(m)
    return out


async def session(url: str, k: int, msgs: list[dict[str, Any]], rate: float, seconds: float
                  ) -> dict[str, Any]:
    async with connect(url, max_size=2**26, open_timeout=60) as ws:
        await ws.send(msgpack.packb({"type": "hello", "protocol": 1, "client": f"bench-{k}",
                                     "sensor": {"preset": "hl2_longthrow"}}))
        welcome = msgpack.unpackb(await ws.recv())
        assert welcome["type"] == "welcome", welcome
        got: list[tuple[float, dict[str, Any]]] = []
        t0 = time.monotonic()

        async def reader() -> None:
            try:
                while True:
                    m = msgpack.unpackb(await ws.recv())
                    got.append((time.monotonic() - t0, m))
            except Exception:  # noqa: BLE001 - the close ends it
                pass

        rd = asyncio.create_task(reader())
        sent = 0
        # Sessions start out of phase, as independent headsets would.
        await asyncio.sleep((k / max(1, rate)) % (1 / rate) if rate else 0)
        while time.monotonic() - t0 < seconds:
            await ws.send(msgpack.packb(dict(msgs[(sent + k) % len(msgs)], seq=sent)))
            sent += 1
            await asyncio.sleep(max(0.0, sent / rate - (time.monotonic() - t0)))
        await ws.send(msgpack.packb({"type": "bye"}))
        await asyncio.wait_for(rd, 120)
    results = [m for _, m in got if m["type"] == "result"]
    errors = [m for _, m in got if m["type"] == "error"]
    times = [t for t, m in got if m["type"] == "result"]
    return {"sent": sent, "results": results, "errors": errors,
            "dropped": sum(m["dropped"] for m in results),
            "max_gap_s": float(np.max(np.diff([0.0, *times]))) if times else float("inf")}


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


async def run_load(base: str, pid: int, n: int, msgs: list[dict[str, Any]], rate: float,
                   seconds: float) -> dict[str, Any]:
    url = base.replace("http", "ws") + "/v1/stream"
    rss0 = rss_mb(pid)
    peak = [rss0]

    async def watch(stop: asyncio.Event) -> None:
        while not stop.is_set():
            peak.append(rss_mb(pid))
            await asyncio.sleep(0.5)

    stop = asyncio.Event()
    w = asyncio.create_task(watch(stop))
    per = await asyncio.gather(*(session(url, k, msgs, rate, seconds) for k in range(n)))
    stop.set()
    await w
    res = [r for s in per for r in s["results"]]
    timing = {k: [r["timing"][k] for r in res] for k in ("total_ms", "decode_ms", "queue_ms",
                                                          "detect_ms")}
    sent = sum(s["sent"] for s in per)
    return {
        "sessions": n, "rate_hz": rate, "seconds": seconds,
        "sent": sent, "answered": len(res), "dropped": sum(s["dropped"] for s in per),
        "drops_exact": all(s["dropped"] == s["sent"] - len(s["results"]) for s in per),
        "errors": sum(len(s["errors"]) for s in per),
        "answered_per_session": [len(s["results"]) for s in per],
        "max_gap_s": max(s["max_gap_s"] for s in per),
        "answers_per_s": len(res) / seconds,
        **{f"{k}_p50": pct(v, 50) for k, v in timing.items()},
        **{f"{k}_p95": pct(v, 95) for k, v in timing.items()},
        "rss_mb_start": rss0, "rss_mb_end": rss_mb(pid), "rss_mb_peak": max(peak),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--random", choices=["cpu", "paper"], default=None,
                    help="serve a random-init model of this config instead of weights")
    ap.add_argument("--sessions", default="1,8")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=5.0)
    ap.add_argument("--max-batch", type=int, default=None)
    ap.add_argument("--data", type=Path, default=None, help="a dataset dir (default: render)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        ckpt = args.checkpoint
        if args.random:
            from dataclasses import replace

            import torch

            from robocal.model.profiles import load_profile
            from robocal.model.train import TRAIN_CPU, make_checkpoint
            from robocal.model.votenet import CONFIGS, VoteNet

            torch.manual_seed(0)
            cfg = replace(CONFIGS[args.random], name=f"{args.random}-random")
            ckpt = tmp / "random.pt"
            torch.save(make_checkpoint(VoteNet(cfg).eval(), TRAIN_CPU,
                                       load_profile("husky_iiwa"), {"random_init": True}), ckpt)
        msgs = frames(args.data, tmp)
        port = free_port()
        env = dict(os.environ, ROBOCAL_LOG_LEVEL="warning",
                   ROBOCAL_MAX_SESSIONS=str(max(int(s) for s in args.sessions.split(","))))
        if args.max_batch:
            env["ROBOCAL_MAX_BATCH"] = str(args.max_batch)
        cmd = [str(Path(sys.executable).with_name("robocal")), "serve", "--port", str(port)]
        if ckpt is not None:
            cmd += ["--checkpoint", str(ckpt)]
        proc = subprocess.Popen(cmd, env=env)
        base = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline:
                try:
                    if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if proc.poll() is not None:
                    sys.exit("server exited before it was ready")
                time.sleep(0.3)
            info = httpx.get(f"{base}/v1/info").json()
            runs = []
            for n in (int(s) for s in args.sessions.split(",")):
                r = asyncio.run(run_load(base, proc.pid, n, msgs, args.rate, args.seconds))
                runs.append(r)
                print(json.dumps({k: (round(v, 1) if isinstance(v, float) else v)
                                  for k, v in r.items()}), flush=True)
        finally:
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(120)
        out = {"host": platform.node(), "cpus": os.cpu_count(), "model": info["model"],
               "checkpoint": str(args.checkpoint or args.random or "shipped"),
               "max_batch": args.max_batch, "load_avg_1m": os.getloadavg()[0],
               "server_exit_code": code, "runs": runs}
        if args.json:
            args.json.write_text(json.dumps(out, indent=1))
        print(f"server exit code {code}; load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
