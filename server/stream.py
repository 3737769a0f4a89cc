"""``GET /v1/stream``: the WebSocket session (PROTOCOL.md).

A session is two tasks over one socket:

- the reader decodes each message (MessagePack, then validation and frame preparation in
  the decode pool) and hands frames to the inference worker; it never waits for the model,
  so a frame that arrives while the previous one still waits replaces it (latest wins);
- the writer sends, in order, what the reader queued in the outbox: results (awaited from
  the worker, in the order the frames came in), errors, and resets (applied in order, so a
  frame sent before a reset still joins the calibration it was sent into).

One writer means one sender per socket, and ordering comes for free. Nothing a client sends
can raise out of the loop: every failure becomes an ``error`` message or a close code.

The endpoint admits a session (auth by header, ``?token=`` or ``token`` in hello; readiness;
a ``max_sessions`` slot in the registry, server/sessions.py), runs its handshake and then the
session; frames go through the shared frame path (server/frames.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid
from collections import deque
from typing import Annotated, Any

import msgpack
import numpy as np
from fastapi import APIRouter, Depends
from pydantic import ValidationError
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from robocal.geometry.sensors import Sensor
from robocal.geometry.upright import HOLOLENS_WORLD_UP
from robocal.server.auth import bearer_token, token_ok
from robocal.server.prep import check_frame, resolve_sensor, resolve_world_up
from robocal.server.runtime import SERVER_NAME, Runtime, get_runtime
from robocal.server.worker import Job, Submit, WorkerStopped
from robocal.wire.protocol import (
    PROTOCOL_VERSION,
    Error,
    ErrorCode,
    Hello,
    ProtocolError,
    Welcome,
    describe_validation_error,
    dump,
)
from robocal.wire.protocol import Frame as FrameMessage

log = logging.getLogger("robocal.stream")
router = APIRouter()

# Close codes (RFC 6455).
CLOSE_NORMAL, CLOSE_GOING_AWAY, CLOSE_UNSUPPORTED_DATA = 1000, 1001, 1003
CLOSE_POLICY, CLOSE_TRY_AGAIN_LATER = 1008, 1013

HELLO_TIMEOUT_S = 30.0
OUTBOX_LIMIT = 64  # queued messages before the reader stops reading (a client not reading)


class SessionLog(logging.LoggerAdapter):
    """Every line of a session carries its id."""

    def process(self, msg: Any, kwargs: Any) -> tuple[Any, Any]:
        return f"[session {self.extra['session']}] {msg}", kwargs


def _unpack(data: bytes) -> dict[str, Any]:
    """One MessagePack map, or ProtocolError(bad_frame)."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as e:  # noqa: BLE001 - msgpack raises several types on garbage
        raise ProtocolError(ErrorCode.bad_frame, f"not a MessagePack message: {e}") from e
    if not isinstance(obj, dict):
        raise ProtocolError(ErrorCode.bad_frame, "a message is a MessagePack map")
    return obj


def _seq_of(obj: dict[str, Any]) -> int | None:
    seq = obj.get("seq")
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else None


class StreamSession:
    """One open /v1/stream session, past its handshake."""

    def __init__(self, ws: WebSocket, runtime: Runtime, session_id: str, hello: Hello,
                 sensor: Sensor | None, world_up: np.ndarray) -> None:
        self.ws, self.runtime, self.id = ws, runtime, session_id
        self.frames, self.metrics = runtime.frames, runtime.metrics
        self.hello, self.sensor, self.world_up = hello, sensor, world_up
        self.cal = self.frames.new_calibration(world_up)
        self.log = SessionLog(log, {"session": session_id})
        self.dropped = 0  # replaced frames not yet reported in a result
        self._out: deque[tuple[str, Any]] = deque()
        self._wake = asyncio.Event()  # outbox not empty
        self._idle = asyncio.Event()  # outbox empty
        self._idle.set()
        self._room = asyncio.Event()  # outbox below its limit
        self._room.set()
        self._drain = asyncio.Event()  # the server is shutting down
        self._reader_idle = asyncio.Event()  # the reader waits for a message (holds none)
        self.done = asyncio.Event()

    # -- outbox ---------------------------------------------------------------------------------

    async def _put(self, kind: str, item: Any) -> None:
        while len(self._out) >= OUTBOX_LIMIT:
            self._room.clear()
            await self._room.wait()
        self._out.append((kind, item))
        self._idle.clear()
        self._wake.set()

    async def _error(self, e: ProtocolError) -> None:
        self.metrics.error(e.code)
        self.log.info("error %s (seq %s): %s", e.code, e.seq, e.message)
        await self._put("msg", dump(Error(code=e.code, message=e.message, seq=e.seq)))

    async def _send(self, obj: dict[str, Any]) -> None:
        await self.ws.send_bytes(msgpack.packb(obj, use_bin_type=True))

    # -- reader ---------------------------------------------------------------------------------

    async def _read_loop(self) -> str:
        """Until the client leaves ('disconnect') or says bye ('bye')."""
        while True:
            self._reader_idle.set()  # only here may a drain cancel the reader
            msg = await self.ws.receive()
            self._reader_idle.clear()
            if msg["type"] == "websocket.disconnect":
                return "disconnect"
            t_received = time.perf_counter()
            obj: dict[str, Any] | None = None
            try:
                data = msg.get("bytes")
                if data is None:
                    raise ProtocolError(ErrorCode.bad_frame,
                                        "messages are binary MessagePack, not text")
                obj = _unpack(data)
                kind = obj.get("type")
                if kind == "frame":
                    await self._on_frame(obj, t_received)
                elif kind == "reset":
                    await self._put("reset", None)
                elif kind == "bye":
                    return "bye"
                elif kind == "hello":
                    raise ProtocolError(ErrorCode.bad_hello, "hello was already received")
                else:
                    raise ProtocolError(ErrorCode.bad_frame, f"unknown message type {kind!r}",
                                        _seq_of(obj))
            except ProtocolError as e:
                await self._error(e)
            except Exception:  # a bug of ours: tell the client, keep the session
                self.log.exception("unexpected error handling a message")
                seq = _seq_of(obj) if obj is not None else None
                await self._error(ProtocolError(ErrorCode.internal, "internal error", seq))

    async def _on_frame(self, obj: dict[str, Any], t_received: float) -> None:
        self.metrics.frames_in.labels("stream").inc()
        seq = _seq_of(obj)
        try:
            frame = FrameMessage.model_validate(obj)
        except ValidationError as e:
            raise ProtocolError(ErrorCode.bad_frame, describe_validation_error(e), seq) from e
        self.frames.check_accepting(frame.seq)
        checked = check_frame(frame, self.sensor, self.world_up, self.runtime.limits)
        job, outcome, old = self.frames.submit(self.id, checked, t_received)
        if outcome is Submit.REPLACED:
            # Latest frame wins: the older one never runs and is never answered.
            with contextlib.suppress(ValueError):
                self._out.remove(("job", old))
            if not old.future.done():
                old.future.set_result(None)
            self.dropped += 1
            self.metrics.frames_dropped.inc()
        await self._put("job", job)

    # -- writer ---------------------------------------------------------------------------------

    async def _write_loop(self) -> None:
        while True:
            while not self._out:
                self._idle.set()
                self._wake.clear()
                await self._wake.wait()
            kind, item = self._out[0]
            if kind == "job":
                await self._answer(item)
            elif kind == "msg":
                await self._send(item)
            elif kind == "reset":
                self.cal.reset()
                self.log.info("calibration reset")
            # Popped only once handled: an empty outbox means nothing is in hand.
            if self._out and self._out[0][1] is item:
                self._out.popleft()
            if len(self._out) < OUTBOX_LIMIT:
                self._room.set()

    async def _answer(self, job: Job) -> None:
        seq = job.context.seq
        try:
            inference = await job.future
        except ProtocolError as e:  # found while decoding (corrupt compressed data)
            err = e
        except WorkerStopped as e:
            err = ProtocolError(ErrorCode.not_ready, str(e), seq)
        except Exception:  # noqa: BLE001 - a bug of ours in decoding or detection
            self.log.exception("seq %s failed", seq)
            err = ProtocolError(ErrorCode.internal, "internal error", seq)
        else:
            if inference is None:  # replaced while the writer waited on it
                return
            try:
                result = self.frames.answer(job.context, inference, self.cal, self.dropped)
            except Exception:  # noqa: BLE001
                self.log.exception("building the result of seq %s failed", seq)
                err = ProtocolError(ErrorCode.internal, "internal error", seq)
            else:
                self.dropped = 0
                self.metrics.frames_answered.labels("stream").inc()
                await self._send(dump(result))
                return
        self.metrics.error(err.code)
        await self._send(dump(Error(code=err.code, message=err.message, seq=err.seq)))

    # -- the session ----------------------------------------------------------------------------

    async def run(self) -> None:
        reader = asyncio.create_task(self._read_loop(), name=f"read-{self.id}")
        writer = asyncio.create_task(self._write_loop(), name=f"write-{self.id}")
        if self.runtime.sessions.draining:  # shutdown began during the handshake
            self._drain.set()
        drain = asyncio.create_task(self._drain.wait(), name=f"drain-{self.id}")
        try:
            done, _ = await asyncio.wait({reader, writer, drain},
                                         return_when=asyncio.FIRST_COMPLETED)
            if writer in done:  # a send failed: the client is gone
                self.log.info("send failed: %r", writer.exception())
                return
            if drain in done:
                # Stop reading, but not in the middle of a message: a frame being decoded
                # is in hand and gets its answer. No await between the check and cancel().
                while not reader.done() and not self._reader_idle.is_set():
                    await self._reader_idle.wait()
                reader.cancel()
                await self._flush(self.runtime.settings.drain_timeout_s)
                await self._close(CLOSE_GOING_AWAY, "server shutting down")
                return
            reason = reader.result() if not reader.cancelled() else "disconnect"
            if reason == "bye":
                await self._flush(self.runtime.settings.drain_timeout_s)
                await self._close(CLOSE_NORMAL, "bye")
        except (WebSocketDisconnect, RuntimeError, OSError) as e:
            self.log.info("connection lost: %s", type(e).__name__)
        finally:
            for t in (reader, writer, drain):
                t.cancel()
            await asyncio.gather(reader, writer, drain, return_exceptions=True)
            self._release()
            self.done.set()

    async def _flush(self, timeout: float) -> None:
        """Wait until everything in hand is sent (or the writer failed, or timeout)."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._idle.wait(), timeout)

    async def _close(self, code: int, reason: str) -> None:
        if self.ws.application_state != WebSocketState.DISCONNECTED:
            with contextlib.suppress(Exception):
                await self.ws.close(code, reason)
        self.log.info("closed %d (%s)", code, reason)

    def _release(self) -> None:
        self.runtime.service.cancel(self.id)
        for kind, item in self._out:
            if kind == "job" and not item.future.done():
                item.future.set_result(None)
        self._out.clear()

    async def drain(self, timeout: float) -> None:
        self._drain.set()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.done.wait(), timeout + 2.0)


# -- the endpoint ------------------------------------------------------------------------------


async def _refuse(ws: WebSocket, runtime: Runtime, code: ErrorCode, message: str,
                  close_code: int) -> None:
    runtime.metrics.error(code)
    with contextlib.suppress(Exception):
        await ws.send_bytes(msgpack.packb(dump(Error(code=code, message=message))))
        await ws.close(close_code, message[:120])


@router.websocket("/v1/stream")
async def stream_endpoint(ws: WebSocket, runtime: Annotated[Runtime, Depends(get_runtime)]
                          ) -> None:
    await ws.accept()
    session_id = uuid.uuid4().hex[:12]
    slog = SessionLog(log, {"session": session_id})
    peer = f"{ws.client.host}:{ws.client.port}" if ws.client else "?"
    sessions, settings = runtime.sessions, runtime.settings
    if sessions.draining:
        return await _refuse(ws, runtime, ErrorCode.not_ready, "the server is shutting down",
                             CLOSE_GOING_AWAY)
    expected = settings.token_value()
    given = bearer_token(ws.headers, ws.query_params)
    if expected is not None and given is not None and not token_ok(given, expected):
        slog.info("wrong token from %s", peer)
        return await _refuse(ws, runtime, ErrorCode.unauthorized, "wrong token", CLOSE_POLICY)
    authed = expected is None or given is not None
    if not runtime.ready:
        return await _refuse(ws, runtime, ErrorCode.not_ready, "the model is still loading"
                             if runtime.service.failure is None else "the model failed to load",
                             CLOSE_TRY_AGAIN_LATER)
    if sessions.full:
        return await _refuse(ws, runtime, ErrorCode.overloaded,
                             f"max_sessions ({settings.max_sessions}) reached",
                             CLOSE_TRY_AGAIN_LATER)
    # The slot is taken before the first await that a second client could overtake.
    with sessions.slot(session_id):
        session = await _handshake(ws, runtime, session_id, slog, authed, expected)
        if session is None:
            return
        sessions.admit(session_id, session)
        slog.info("open: client %r from %s, sensor %s", session.hello.client, peer,
                  session.sensor.preset or f"{session.sensor.width}x{session.sensor.height}"
                  if session.sensor else "none (points)")
        await session.run()


async def _handshake(ws: WebSocket, runtime: Runtime, session_id: str, slog: SessionLog,
                     authed: bool, expected: str | None) -> StreamSession | None:
    """Read and check hello; answer welcome, or error and close. None if refused."""
    try:
        msg = await asyncio.wait_for(ws.receive(), HELLO_TIMEOUT_S)
    except TimeoutError:
        await _refuse(ws, runtime, ErrorCode.bad_hello, "no hello", CLOSE_UNSUPPORTED_DATA)
        return None
    if msg["type"] == "websocket.disconnect":
        return None
    obj: dict[str, Any] | None = None
    if msg.get("bytes") is not None:
        with contextlib.suppress(ProtocolError):
            obj = _unpack(msg["bytes"])
    if not authed:
        tok = obj.get("token") if obj is not None else None
        if not (isinstance(tok, str) and token_ok(tok, expected)):
            slog.info("missing or wrong token")
            await _refuse(ws, runtime, ErrorCode.unauthorized, "missing or wrong token",
                          CLOSE_POLICY)
            return None
    try:
        if obj is None:
            raise ValueError("the first message must be a MessagePack hello")
        if obj.get("type") != "hello":
            raise ValueError(f"the first message must be hello, got {obj.get('type')!r}")
        try:
            hello = Hello.model_validate(obj)
        except ValidationError as e:
            raise ValueError(describe_validation_error(e)) from e
        if hello.protocol != PROTOCOL_VERSION:
            raise ValueError(f"protocol {hello.protocol} is not supported; this server "
                             f"speaks {PROTOCOL_VERSION}")
        world_up = resolve_world_up(hello.world_up, HOLOLENS_WORLD_UP)
        sensor = None
        if hello.sensor is not None:
            sensor = await runtime.service.run_in_pool(resolve_sensor, hello.sensor,
                                                       runtime.limits)
    except ValueError as e:
        slog.info("bad hello: %s", e)
        await _refuse(ws, runtime, ErrorCode.bad_hello, str(e), CLOSE_UNSUPPORTED_DATA)
        return None
    welcome = Welcome(session=session_id, server=SERVER_NAME, model=runtime.service.model_info,
                      limits=runtime.wire_limits())
    await ws.send_bytes(msgpack.packb(dump(welcome), use_bin_type=True))
    return StreamSession(ws, runtime, session_id, hello, sensor, world_up)
