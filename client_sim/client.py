"""One simulated headset session against a server: hello, frames at the sensor's clock, bye.

The sender takes frames from a CaptureSource in order and sends each at its slot on the
sensor's clock (``start + seq / fps``). A frame that is not ready at its slot (the renderer
is slower than the sensor) goes out as soon as it is and counts as late; the clock then
restarts from it, so a slow source is sent at the rate it manages, never faster than the
sensor's, and never in bursts. The receiver reads results and errors as they come and pairs
them with the frames' records by seq. Where a frame's sequence changes (a replayed dataset
of several sessions), a ``reset`` goes first: the new sequence has another world anchor.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Protocol

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from robocal.client_sim import wire
from robocal.client_sim.captures import Capture, CaptureSource
from robocal.client_sim.records import FrameRecord
from robocal.geometry.sensors import Sensor
from robocal.wire.protocol import Error, Result, Welcome

# The measured default (docs/benchmarks.md, "Codecs"): the smallest depth frames of all the
# codecs (a third smaller than zstd's) for about 1 ms of CPU, encode and decode together.
DEFAULT_CODEC = "rvl"
CLIENT_NAME = "robocal-sim"


class SessionError(RuntimeError):
    """The session could not start (refused, unreachable) or broke off."""


class SessionObserver(Protocol):
    def on_sent(self, rec: FrameRecord) -> None: ...

    def on_answer(self, rec: FrameRecord) -> None: ...

    def on_error(self, text: str) -> None: ...


class _Quiet:
    def on_sent(self, rec: FrameRecord) -> None:
        pass

    def on_answer(self, rec: FrameRecord) -> None:
        pass

    def on_error(self, text: str) -> None:
        pass


@dataclass
class ClientConfig:
    url: str
    token: str | None = None
    fps: float | None = None  # None: the source's (the sensor's) rate
    codec: str = DEFAULT_CODEC
    client: str = CLIENT_NAME
    prefill: int = 0  # frames the source must have ready before the clock starts
    open_timeout_s: float = 20.0
    answer_timeout_s: float = 60.0  # after bye, how long the server may take to finish


@dataclass
class SessionRun:
    welcome: Welcome
    target_rate_hz: float
    records: list[FrameRecord] = field(default_factory=list)
    session_errors: list[str] = field(default_factory=list)  # not tied to one frame
    resets: int = 0
    close_code: int | None = None
    by_seq: dict[int, FrameRecord] = field(default_factory=dict, repr=False)


def encode_frame(frame: Capture, seq: int, codec: str, sensor: Sensor) -> bytes:
    msg = wire.frame(seq, frame.t, frame.T_world_camera, frame.T_map_base, codec,
                     depth=frame.depth, points=frame.points, sensor=sensor, joints=frame.joints)
    return wire.pack(msg)


async def open_session(cfg: ClientConfig, sensor: Sensor | None,
                       world_up: tuple[float, float, float]
                       ) -> tuple[ClientConnection, Welcome]:
    """Connect and say hello; SessionError if the server refuses or cannot be reached."""
    headers = {"Authorization": f"Bearer {cfg.token}"} if cfg.token else None
    try:
        ws = await connect(cfg.url, additional_headers=headers, max_size=2**26,
                           open_timeout=cfg.open_timeout_s, compression=None)
    except (OSError, InvalidHandshake, TimeoutError) as e:
        raise SessionError(f"cannot connect to {cfg.url}: {e}") from e
    # Refused before hello (a wrong Bearer token): the send fails, the error is buffered.
    with contextlib.suppress(ConnectionClosed):
        await ws.send(wire.pack(wire.hello(sensor, world_up, cfg.client)))
    try:
        first = wire.parse(await asyncio.wait_for(ws.recv(), cfg.open_timeout_s))
    except ConnectionClosed as e:
        await ws.close()
        why = f"code {e.rcvd.code}, {e.rcvd.reason!r}" if e.rcvd is not None else "no reason"
        raise SessionError(f"{cfg.url} closed the session before welcome ({why})") from e
    except (TimeoutError, wire.UnexpectedMessage) as e:
        await ws.close()
        raise SessionError(f"no welcome from {cfg.url}: {e!r}") from e
    if isinstance(first, Error):
        await ws.close()
        raise SessionError(f"refused by the server: {first.code}: {first.message}")
    if not isinstance(first, Welcome):
        await ws.close()
        raise SessionError(f"expected welcome, got {first.type}")
    return ws, first


async def messages(ws: ClientConnection, on_garbage: Callable[[str], None]
                   ) -> AsyncIterator[tuple[float, wire.ServerMessage]]:
    """The server's messages as they arrive, each with when it was read (perf_counter), until
    the socket closes; what is not a server message goes to ``on_garbage``."""
    with contextlib.suppress(ConnectionClosed):
        async for data in ws:
            now = time.perf_counter()
            try:
                msg = wire.parse(data)
            except wire.UnexpectedMessage as e:
                on_garbage(str(e))
                continue
            yield now, msg


async def _receive(ws: ClientConnection, run: SessionRun, view: SessionObserver) -> None:
    def session_error(text: str) -> None:
        run.session_errors.append(text)
        view.on_error(text)

    async for now, msg in messages(ws, session_error):
        rec = run.by_seq.get(getattr(msg, "seq", None))  # type: ignore[arg-type]
        if isinstance(msg, Result) and rec is not None:
            rec.apply(msg, now)
            view.on_answer(rec)
        elif isinstance(msg, Error) and rec is not None:
            rec.apply_error(msg)
            view.on_error(f"seq {msg.seq}: {rec.error}")
        else:
            session_error(f"{msg.code}: {msg.message}" if isinstance(msg, Error)
                          else f"unexpected {msg.type} (seq {getattr(msg, 'seq', None)})")
    run.close_code = ws.close_code


async def _send_all(ws: ClientConnection, cfg: ClientConfig, source: CaptureSource,
                    run: SessionRun, view: SessionObserver) -> None:
    period = 1.0 / run.target_rate_hz
    await asyncio.to_thread(source.wait_buffered, cfg.prefill)
    start = 0.0  # the clock starts once the first frame is ready to go
    sequence: str | None = None
    seq = 0
    while True:
        frame = await asyncio.to_thread(source.next)
        if frame is None:
            return
        if sequence is not None and frame.sequence != sequence:
            await ws.send(wire.reset())  # another session's frames: another world anchor
            run.resets += 1
        sequence = frame.sequence
        t_enc = time.perf_counter()
        data = await asyncio.to_thread(encode_frame, frame, seq, cfg.codec, source.sensor)
        encode_ms = (time.perf_counter() - t_enc) * 1e3
        if seq == 0:
            start = time.perf_counter()
        nominal = start + seq * period
        delay = nominal - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        elif -delay > 0.5 * period:
            # Late: the source could not keep up. The clock restarts from now, so what
            # follows keeps the sensor's spacing (no burst to catch up).
            start -= delay
        rec = FrameRecord(seq=seq, t=frame.t, sequence=frame.sequence, nominal_at=nominal,
                          sent_at=time.perf_counter(), bytes=len(data), encode_ms=encode_ms,
                          truth=frame.truth)
        run.records.append(rec)
        run.by_seq[seq] = rec
        await ws.send(data)
        view.on_sent(rec)
        seq += 1


async def close_session(ws: ClientConnection, receiver: asyncio.Task) -> None:
    """Stop the receiving task and close the socket, whatever state either is in."""
    receiver.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await receiver
    await ws.close()


def close_code_error(code: int | None) -> str | None:
    """The error to report for the server's close code (None: a normal close, or none yet)."""
    return None if code in (1000, None) else f"the server closed with code {code}"


async def run_session(cfg: ClientConfig, source: CaptureSource,
                      view: SessionObserver | None = None) -> SessionRun:
    """Play the source's frames to the server; returns every frame's record."""
    view = view or _Quiet()
    ws, welcome = await open_session(cfg, source.sensor, source.world_up)
    run = SessionRun(welcome=welcome, target_rate_hz=cfg.fps or source.rate_hz)
    receiver = asyncio.create_task(_receive(ws, run, view), name="receive")
    try:
        try:
            await _send_all(ws, cfg, source, run, view)
            await ws.send(wire.bye())
        except ConnectionClosed as e:
            run.session_errors.append(f"the server closed the session: {e}")
        # After bye the server answers the frame in hand and closes (1000).
        try:
            await asyncio.wait_for(asyncio.shield(receiver), cfg.answer_timeout_s)
        except TimeoutError:
            run.session_errors.append(f"no close within {cfg.answer_timeout_s:.0f} s of bye")
    finally:
        await close_session(ws, receiver)
    if (err := close_code_error(run.close_code)) and not run.session_errors:
        run.session_errors.append(err)
    return run
