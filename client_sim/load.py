"""``robocal load``: N concurrent headset sessions against a server, and a JSON report.

Frames are rendered (or read from a dataset) and encoded once, before the clock starts:
nothing is rendered during the test, so the client's CPU goes to sending and receiving.
Each session has its own WebSocket and sends the frames in turn at ``fps`` with T_map_base
(so the server runs the calibration too), staggered across sessions so that they do not all
send in the same instant. A session stops after ``duration_s`` (or ``duration_s * fps``
frames), says bye and waits for its last answers; the whole test is bounded by
``duration_s + grace_s``.

Latency is the round trip a client sees: from handing a frame to the socket to reading its
result. Frames the server replaced by a newer one of the same session (latest frame wins,
PROTOCOL.md) are drops, not errors; errors are error messages, refused or broken sessions.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
from pydantic import BaseModel
from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text
from websockets.exceptions import ConnectionClosed

from robocal.client_sim import wire
from robocal.client_sim.captures import Capture
from robocal.client_sim.client import (
    DEFAULT_CODEC,
    ClientConfig,
    SessionError,
    close_code_error,
    close_session,
    messages,
    open_session,
)
from robocal.client_sim.summary import Percentiles, percentiles
from robocal.geometry.sensors import Sensor
from robocal.wire.protocol import Error, Result


@dataclass
class LoadOptions:
    url: str
    clients: int = 8
    duration_s: float = 30.0
    fps: float | None = None  # None: the sensor's rate
    codec: str = DEFAULT_CODEC
    token: str | None = None
    dataset: Path | None = None
    sensor: str = "hl2_longthrow"
    frames: int = 10  # distinct frames, rendered or read once and sent in turn
    seed: int = 0
    grace_s: float = 30.0  # after the last frame, how long answers may take


@dataclass
class Encoded:
    """A frame's message with everything but seq and t fixed (packed per send: cheap)."""

    body: dict
    nbytes: int


@dataclass
class SessionStats:
    index: int
    sent: int = 0
    answered: int = 0
    dropped: int = 0  # the results' ``dropped``
    bytes: int = 0
    rtt_ms: list[float] = field(default_factory=list)
    server_ms: list[float] = field(default_factory=list)
    answer_times: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    close_code: int | None = None


class SessionReport(BaseModel):
    index: int
    sent: int
    answered: int
    dropped: int
    errors: int
    longest_wait_s: float | None  # the longest gap between two answers (or to the first)


class LoadReport(BaseModel):
    url: str
    clients: int
    duration_s: float
    fps: float
    codec: str
    frames_source: str
    frames_sent: int
    answered: int
    dropped: int
    unanswered: int
    errors: int
    error_messages: list[str]
    offered_fps: float
    answers_per_s: float
    latency_ms: Percentiles
    server_ms: Percentiles
    bytes_per_frame: float
    sent_mbit_s: float
    wall_s: float
    sessions: list[SessionReport]


def prepare_frames(frames: list[Capture], codec: str, sensor: Sensor) -> list[Encoded]:
    out = []
    for f in frames:
        msg = wire.frame(0, f.t, f.T_world_camera, f.T_map_base, codec, depth=f.depth,
                         points=f.points, sensor=sensor)
        body = msg.model_dump(mode="python", exclude_none=True)
        out.append(Encoded(body, len(msgpack.packb(body, use_bin_type=True))))
    return out


def load_frames(opts: LoadOptions) -> tuple[list[Capture], Sensor, tuple[float, ...], str]:
    """The frames to send, rendered in this process (before the test) or read."""
    if opts.dataset is not None:
        from robocal.client_sim.replay import DatasetReplay

        src = DatasetReplay(opts.dataset, limit=opts.frames)
        frames = [src.frame(i) for i in range(src.n_frames)]
        return frames, src.sensor, src.world_up, src.description
    from robocal.client_sim.render import LiveRenderer, RenderSpec

    spec = RenderSpec(seed=opts.seed, n_frames=opts.frames, sensor=opts.sensor)
    scenario, sensor, profile = spec.make()
    renderer = LiveRenderer(scenario, sensor, profile, spec.cfg, spec.seed)
    frames = [renderer.frame(k) for k in range(opts.frames)]
    return frames, sensor, (0.0, 1.0, 0.0), f"{opts.frames} rendered {opts.sensor} frames"


async def _session(i: int, opts: LoadOptions, fps: float, frames: list[Encoded],
                   sensor: Sensor, world_up: tuple[float, ...], t_start: float,
                   stats: SessionStats) -> None:
    cfg = ClientConfig(url=opts.url, token=opts.token, codec=opts.codec,
                       client=f"robocal-load-{i}")
    try:
        ws, _ = await open_session(cfg, sensor, tuple(world_up))  # type: ignore[arg-type]
    except SessionError as e:
        stats.errors.append(str(e))
        return
    sent_at: dict[int, float] = {}

    async def receive() -> None:
        async for now, msg in messages(ws, stats.errors.append):
            if isinstance(msg, Result) and msg.seq in sent_at:
                stats.answered += 1
                stats.dropped += msg.dropped
                stats.rtt_ms.append((now - sent_at[msg.seq]) * 1e3)
                stats.server_ms.append(msg.timing.total_ms)
                stats.answer_times.append(now)
            elif isinstance(msg, Error):
                stats.errors.append(f"{msg.code}: {msg.message} (seq {msg.seq})")
            else:
                stats.errors.append(f"unexpected {msg.type}")
        stats.close_code = ws.close_code

    receiver = asyncio.create_task(receive())
    period = 1.0 / fps
    n_max = max(1, round(opts.duration_s * fps))
    # Sessions start spread over one frame interval: no synchronised bursts.
    first = t_start + period * i / max(1, opts.clients)
    deadline = t_start + opts.duration_s
    try:
        for seq in range(n_max):
            due = first + seq * period
            if due >= deadline:
                break
            await asyncio.sleep(max(0.0, due - time.perf_counter()))
            enc = frames[seq % len(frames)]
            body = {**enc.body, "seq": seq, "t": enc.body["t"] + seq * period}
            data = msgpack.packb(body, use_bin_type=True)
            sent_at[seq] = time.perf_counter()
            await ws.send(data)
            stats.sent += 1
            stats.bytes += len(data)
        await ws.send(wire.bye())
        await asyncio.wait_for(asyncio.shield(receiver), opts.grace_s)
    except ConnectionClosed as e:
        stats.errors.append(f"the server closed the session: {e}")
    except TimeoutError:
        stats.errors.append(f"no close within {opts.grace_s:.0f} s of bye")
    finally:
        await close_session(ws, receiver)
    if (err := close_code_error(stats.close_code)) and not stats.errors:
        stats.errors.append(err)


def _longest_wait(t_start: float, times: list[float]) -> float | None:
    if not times:
        return None
    return float(np.max(np.diff([t_start, *times])))


@dataclass(frozen=True)
class LoadProgress:
    """The whole test's counts so far (every session together)."""

    elapsed_s: float
    sent: int
    answered: int
    dropped: int
    errors: int

    @classmethod
    def of(cls, stats: list[SessionStats], t_start: float) -> LoadProgress:
        return cls(elapsed_s=max(0.0, time.perf_counter() - t_start),
                   sent=sum(s.sent for s in stats), answered=sum(s.answered for s in stats),
                   dropped=sum(s.dropped for s in stats),
                   errors=sum(len(s.errors) for s in stats))

    def line(self) -> str:
        return (f"{self.elapsed_s:5.1f} s: sent {self.sent}, answered {self.answered}, "
                f"dropped {self.dropped}, errors {self.errors}")


ProgressCallback = Callable[[LoadProgress], None]
PROGRESS_PERIOD_S = 1.0


async def _report_progress(stats: list[SessionStats], t_start: float,
                           progress: ProgressCallback) -> None:
    while True:
        await asyncio.sleep(PROGRESS_PERIOD_S)
        progress(LoadProgress.of(stats, t_start))


async def run_load_async(opts: LoadOptions, frames: list[Encoded], sensor: Sensor,
                         world_up: tuple[float, ...], fps: float, source: str,
                         progress: ProgressCallback | None = None) -> LoadReport:
    """The test; ``progress`` (if given) hears the counts every second and once at the end."""
    stats = [SessionStats(i) for i in range(opts.clients)]
    t_start = time.perf_counter() + 0.5  # time for every session to connect first
    ticker = (asyncio.create_task(_report_progress(stats, t_start, progress))
              if progress is not None else None)
    try:
        await asyncio.gather(*(_session(i, opts, fps, frames, sensor, world_up, t_start, s)
                               for i, s in enumerate(stats)))
    finally:
        if ticker is not None:
            ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await ticker
    if progress is not None:
        progress(LoadProgress.of(stats, t_start))
    wall = time.perf_counter() - t_start
    sent = sum(s.sent for s in stats)
    answered = sum(s.answered for s in stats)
    errors = [e for s in stats for e in s.errors]
    answer_times = [t for s in stats for t in s.answer_times]
    span = (max(answer_times) - t_start) if answer_times else wall
    return LoadReport(
        url=opts.url, clients=opts.clients, duration_s=opts.duration_s, fps=fps,
        codec=opts.codec, frames_source=source, frames_sent=sent, answered=answered,
        dropped=sum(s.dropped for s in stats), unanswered=sent - answered,
        errors=len(errors), error_messages=errors[:20],
        offered_fps=opts.clients * fps, answers_per_s=answered / max(span, 1e-9),
        latency_ms=percentiles([x for s in stats for x in s.rtt_ms]),
        server_ms=percentiles([x for s in stats for x in s.server_ms]),
        bytes_per_frame=sum(s.bytes for s in stats) / max(sent, 1),
        sent_mbit_s=sum(s.bytes for s in stats) * 8 / 1e6 / max(opts.duration_s, 1e-9),
        wall_s=wall,
        sessions=[SessionReport(index=s.index, sent=s.sent, answered=s.answered,
                                dropped=s.dropped, errors=len(s.errors),
                                longest_wait_s=_longest_wait(t_start, s.answer_times))
                  for s in stats])


def run_load(opts: LoadOptions, progress: ProgressCallback | None = None) -> LoadReport:
    wire.check_codec(opts.codec)
    frames, sensor, world_up, source = load_frames(opts)
    fps = opts.fps or sensor.rate_hz
    encoded = prepare_frames(frames, opts.codec, sensor)
    return asyncio.run(run_load_async(opts, encoded, sensor, world_up, fps, source, progress))


class ProgressLine:
    """``robocal load``'s live line: on a terminal one line redrawn each second (rich.live);
    elsewhere (CI logs, a pipe) one plain line per second, so that a log shows the test
    advancing too."""

    def __init__(self, console: Console) -> None:
        self.console = console
        self.live: Live | None = None

    def __enter__(self) -> ProgressLine:
        if self.console.is_terminal:
            self.live = Live(Text("connecting ..."), console=self.console,
                             refresh_per_second=4, transient=False)
            self.live.__enter__()
        return self

    def update(self, p: LoadProgress) -> None:
        if self.live is not None:
            self.live.update(Text(p.line()))
        else:
            self.console.print(p.line(), highlight=False)

    def __exit__(self, *exc: object) -> None:
        if self.live is not None:
            self.live.__exit__(None, None, None)
            self.live = None


def report_table(r: LoadReport) -> Table:
    t = Table(title=f"robocal load: {r.clients} sessions x {r.fps:g} Hz for {r.duration_s:g} s "
                    f"-> {r.url}", title_justify="left", show_header=False, pad_edge=False)
    t.add_column("what")
    t.add_column("value")
    lat, srv = r.latency_ms, r.server_ms
    t.add_row("frames", f"{r.frames_sent} sent ({r.offered_fps:g}/s offered), {r.answered} "
                        f"answered, {r.dropped} dropped (latest frame wins), {r.unanswered} "
                        "unanswered")
    t.add_row("throughput", f"{r.answers_per_s:.2f} answers/s")
    t.add_row("round trip ms", f"p50 {_fmt(lat.p50)}  p95 {_fmt(lat.p95)}  p99 {_fmt(lat.p99)}"
                               f"  max {_fmt(lat.max)}")
    t.add_row("server total_ms", f"p50 {_fmt(srv.p50)}  p95 {_fmt(srv.p95)}  p99 {_fmt(srv.p99)}")
    t.add_row("bytes per frame", f"{r.bytes_per_frame / 1e3:.1f} kB ({r.codec}), "
                                 f"{r.sent_mbit_s:.2f} Mbit/s sent")
    waits = [s.longest_wait_s for s in r.sessions if s.longest_wait_s is not None]
    t.add_row("sessions", f"answers per session {min(s.answered for s in r.sessions)} to "
                          f"{max(s.answered for s in r.sessions)}; longest wait for an answer "
                          f"{_fmt(max(waits) if waits else None, '.1f')} s")
    t.add_row("errors", str(r.errors) + "".join(f"\n  {m}" for m in r.error_messages[:5]))
    t.add_row("frames", r.frames_source)
    return t


def _fmt(v: float | None, f: str = ".0f") -> str:
    return "-" if v is None else format(v, f)
