"""Soak test: N headset sessions at a rate for a long time against a real server.

Usage:
    python benchmarks/soak.py [--minutes 30] [--sessions 8] [--rate 5] [--codec rvl]
        [--checkpoint PATH] [--url ws://HOST:PORT/v1/stream [--pid PID]]
        [--sample-s 10] [--max-growth-mb-h 25] [--json OUT]

Without ``--url`` it starts a real ``robocal serve`` subprocess on a free loopback port
(client_sim/server_process.py) and stops it at the end (SIGTERM: the server drains and
must exit 0). The sessions are ``robocal load``'s (client_sim/load.py): frames rendered and
encoded once, each session its own WebSocket, staggered, with T_map_base; this script adds
what a soak needs on top of a load test:

- the server's resident memory (RSS, the process and its children), sampled every
  ``--sample-s`` seconds, and a least-squares slope over the second half of the run (the
  first half holds the warm-up: allocator pools, torch's caches), in MB per hour, with its
  standard error: RSS swings by tens of MB as the allocator's pools come and go, so growth
  fails the run only where the slope exceeds the limit by more than two standard errors;
- every frame accounted for, per session and in total: answered + dropped + errors = sent
  (PROTOCOL.md: a frame replaced while waiting counts in the next result's ``dropped``,
  each frame is answered at most once, so a frame answered twice or lost unbalances it);
- the server's own counters (GET /metrics) at the start and the end, beside the client's;
- the machine's load average over the run (a shared machine makes latencies pessimistic).

Exit 1 if any error, an unbalanced account, memory growth above ``--max-growth-mb-h``, or
(when it started the server) an unclean server exit.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from rich.console import Console
from rich.table import Table

from robocal.client_sim.load import (
    LoadOptions,
    LoadReport,
    load_frames,
    prepare_frames,
    report_table,
    run_load_async,
)
from robocal.client_sim.server_process import ServerProcess
from robocal.wire.codecs import CODECS

try:  # psutil counts the children too; without it, /proc of the one process
    import psutil
except ImportError:  # pragma: no cover - psutil is in the environment here
    psutil = None


def rss_mb(pid: int) -> float | None:
    """Resident memory of ``pid`` and its children in MB; None once the process is gone."""
    if psutil is not None:
        try:
            proc = psutil.Process(pid)
            total = proc.memory_info().rss
            for child in proc.children(recursive=True):
                with contextlib.suppress(psutil.Error):
                    total += child.memory_info().rss
            return total / 2**20
        except psutil.Error:
            return None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def server_counters(http_url: str) -> dict[str, float] | None:
    """The server's frame and error counters from /metrics, summed over labels."""
    names = ("robocal_frames_received_total", "robocal_frames_answered_total",
             "robocal_frames_dropped_total", "robocal_errors_total")
    try:
        text = httpx.get(f"{http_url}/metrics", timeout=5).text
    except httpx.HTTPError:
        return None
    out = dict.fromkeys(names, 0.0)
    for line in text.splitlines():
        name = line.split("{", 1)[0].split(" ", 1)[0]
        if name in out:
            out[name] += float(line.rsplit(" ", 1)[1])
    return {k.removeprefix("robocal_").removesuffix("_total"): v for k, v in out.items()}


@dataclass
class Sample:
    t_s: float  # since the sessions' clock started
    rss_mb: float | None
    load1: float


@dataclass
class Memory:
    samples: list[Sample] = field(default_factory=list)

    def values(self) -> tuple[np.ndarray, np.ndarray]:
        ok = [s for s in self.samples if s.rss_mb is not None]
        return (np.array([s.t_s for s in ok], dtype=np.float64),
                np.array([s.rss_mb for s in ok], dtype=np.float64))

    def slope_mb_per_h(self) -> tuple[float, float] | None:
        """Least-squares slope of RSS over the second half of the run and its standard
        error, MB per hour (None with fewer than 4 samples there)."""
        t, rss = self.values()
        late = t >= t[-1] / 2 if t.size else t.astype(bool)
        if late.sum() < 4:
            return None
        (slope, _), cov = np.polyfit(t[late], rss[late], 1, cov=True)
        return float(slope * 3600.0), float(np.sqrt(cov[0, 0]) * 3600.0)

    def summary(self) -> dict[str, Any]:
        t, rss = self.values()
        fit = self.slope_mb_per_h()
        loads = [s.load1 for s in self.samples]
        return {
            "samples": len(rss),
            "start_mb": float(rss[0]) if rss.size else None,
            "end_mb": float(rss[-1]) if rss.size else None,
            "peak_mb": float(rss.max()) if rss.size else None,
            "second_half_slope_mb_per_h": None if fit is None else fit[0],
            "second_half_slope_se_mb_per_h": None if fit is None else fit[1],
            "load_avg_1min": {"min": min(loads), "mean": float(np.mean(loads)),
                              "max": max(loads)} if loads else None,
        }


async def sample_memory(pid: int | None, http_url: str | None, every_s: float,
                        t_start: float, memory: Memory, stop: asyncio.Event,
                        console: Console) -> None:
    """RSS every ``every_s`` until ``stop``; a progress line once a minute."""
    last_print = -60.0
    while not stop.is_set():
        now = time.perf_counter() - t_start
        rss = rss_mb(pid) if pid is not None else None
        memory.samples.append(Sample(max(now, 0.0), rss, os.getloadavg()[0]))
        if now - last_print >= 60.0:
            last_print = now
            counters = (await asyncio.to_thread(server_counters, http_url)
                        if http_url else None)
            seen = "" if counters is None else (
                f", server: {counters['frames_received']:.0f} received, "
                f"{counters['frames_answered']:.0f} answered, "
                f"{counters['frames_dropped']:.0f} dropped, {counters['errors']:.0f} errors")
            console.print(f"[{now / 60:5.1f} min] RSS "
                          f"{'-' if rss is None else f'{rss:.0f} MB'}, load "
                          f"{os.getloadavg()[0]:.2f}{seen}", highlight=False)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), every_s)


def accounting(report: LoadReport) -> dict[str, Any]:
    """answered + dropped + errors = sent, per session and in total."""
    sessions = []
    for s in report.sessions:
        accounted = s.answered + s.dropped + s.errors
        sessions.append({"index": s.index, "sent": s.sent, "answered": s.answered,
                         "dropped": s.dropped, "errors": s.errors,
                         "balance": accounted - s.sent, "longest_wait_s": s.longest_wait_s})
    total = report.answered + report.dropped + report.errors
    return {"sessions": sessions, "sent": report.frames_sent, "answered": report.answered,
            "dropped": report.dropped, "errors": report.errors,
            "balance": total - report.frames_sent,
            "balanced": total == report.frames_sent and all(s["balance"] == 0
                                                            for s in sessions)}


async def soak(opts: LoadOptions, pid: int | None, http_url: str | None, sample_s: float,
               console: Console) -> tuple[LoadReport, Memory]:
    frames, sensor, world_up, source = load_frames(opts)
    fps = opts.fps or sensor.rate_hz
    encoded = prepare_frames(frames, opts.codec, sensor)
    memory, stop = Memory(), asyncio.Event()
    t0 = time.perf_counter()
    sampler = asyncio.create_task(sample_memory(pid, http_url, sample_s, t0, memory, stop,
                                                console))
    try:
        report = await run_load_async(opts, encoded, sensor, world_up, fps, source)
    finally:
        stop.set()
        await sampler
    return report, memory


def session_table(acc: dict[str, Any]) -> Table:
    t = Table(title="every frame accounted for: answered + dropped + errors = sent",
              title_justify="left")
    for col in ("session", "sent", "answered", "dropped", "errors", "balance", "longest wait s"):
        t.add_column(col, justify="right")
    rows = [*acc["sessions"], {"index": "total", **{k: acc[k] for k in
                                                     ("sent", "answered", "dropped", "errors",
                                                      "balance")}, "longest_wait_s": None}]
    for s in rows:
        wait = s["longest_wait_s"]
        t.add_row(str(s["index"]), str(s["sent"]), str(s["answered"]), str(s["dropped"]),
                  str(s["errors"]), f"{s['balance']:+d}", "-" if wait is None else f"{wait:.1f}")
    return t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="how long each session sends")
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--rate", type=float, default=5.0, help="frames per second per session")
    ap.add_argument("--codec", default="rvl", choices=sorted(CODECS))
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="served checkpoint (default: the shipped weights)")
    ap.add_argument("--url", default=None,
                    help="soak this server's stream instead of starting one")
    ap.add_argument("--pid", type=int, default=None,
                    help="with --url: the server's process id, for its memory")
    ap.add_argument("--token", default=None)
    ap.add_argument("--sample-s", type=float, default=10.0, help="memory sampling period")
    ap.add_argument("--max-growth-mb-h", type=float, default=25.0,
                    help="fail above this RSS slope over the second half (MB/hour)")
    ap.add_argument("--json", type=Path, default=None, help="write the summary here")
    ap.add_argument("--note", default="", help="free text kept in the summary (the commit)")
    args = ap.parse_args(argv)
    console = Console(width=110)  # a log file (nohup) has no terminal width

    server: ServerProcess | None = None
    if args.url is None:
        server = ServerProcess(checkpoint=args.checkpoint, token=args.token).start()
        ready_s = server.wait_ready(180.0)
        console.print(f"server pid {server.proc.pid} on {server.ws}, ready in {ready_s:.1f} s")
        url, pid, http_url = server.ws, server.proc.pid, server.http
    else:
        url, pid = args.url, args.pid
        http_url = url.replace("ws://", "http://").replace("wss://", "https://").removesuffix(
            "/v1/stream")
    opts = LoadOptions(url=url, clients=args.sessions, duration_s=args.minutes * 60.0,
                       fps=args.rate, codec=args.codec, token=args.token)
    started = dt.datetime.now(dt.UTC)
    counters_before = server_counters(http_url)
    exit_code: int | None = None
    try:
        report, memory = asyncio.run(soak(opts, pid, http_url, args.sample_s, console))
        counters_after = server_counters(http_url)
    finally:
        if server is not None:
            exit_code = server.stop()

    acc = accounting(report)
    mem = memory.summary()
    failures = []
    if report.errors:
        failures.append(f"{report.errors} errors: {report.error_messages[:3]}")
    if not acc["balanced"]:
        failures.append(f"the account does not balance (total {acc['balance']:+d})")
    slope, se = mem["second_half_slope_mb_per_h"], mem["second_half_slope_se_mb_per_h"]
    # The allocator's pools swing RSS by tens of MB at random: growth counts only where the
    # slope is above the limit by more than twice its standard error.
    if slope is not None and slope - 2 * se > args.max_growth_mb_h:
        failures.append(f"RSS grows {slope:.1f} +- {se:.1f} MB/h over the second half "
                        f"(limit {args.max_growth_mb_h:g})")
    if server is not None and exit_code != 0:
        failures.append(f"the server exited with {exit_code} on SIGTERM")

    def delta(name: str) -> float | None:
        if counters_before is None or counters_after is None:
            return None
        return counters_after[name] - counters_before[name]

    summary = {
        "started_utc": started.isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "note": args.note,
        "url": url, "server_started_here": server is not None,
        "server_exit_code": exit_code,
        "sessions": args.sessions, "rate_hz": args.rate, "minutes": args.minutes,
        "codec": args.codec,
        "accounting": acc,
        "memory": mem,
        "memory_samples": [asdict(s) for s in memory.samples],
        "server_counters_delta": {k: delta(k) for k in (counters_after or {})},
        "latency_ms": report.latency_ms.model_dump(),
        "server_total_ms": report.server_ms.model_dump(),
        "answers_per_s": report.answers_per_s,
        "load_report": report.model_dump(exclude={"sessions"}),
        "ok": not failures,
        "failures": failures,
    }
    console.print(report_table(report))
    console.print(session_table(acc))
    lat = report.latency_ms
    console.print(
        f"RSS start {mem['start_mb']:.0f} MB, end {mem['end_mb']:.0f} MB, peak "
        f"{mem['peak_mb']:.0f} MB, second-half slope "
        f"{'-' if slope is None else f'{slope:+.1f} +- {se:.1f}'} MB/h; round trip p50 "
        f"{lat.p50 or float('nan'):.0f} ms, p95 {lat.p95 or float('nan'):.0f} ms; load average "
        f"{mem['load_avg_1min']['mean']:.2f} (max {mem['load_avg_1min']['max']:.2f}) on "
        f"{os.cpu_count()} CPUs" if mem["start_mb"] is not None else "RSS not sampled (no pid)",
        highlight=False)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2))
        console.print(f"summary: {args.json}")
    for f in failures:
        console.print(f"[red]FAIL[/red] {f}")
    console.print("OK" if not failures else "FAIL")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
