"""The session registry and its drain.

Who is being served: open /v1/stream sessions (each holding a ``max_sessions`` slot from the
start of its handshake) and /v1/predict requests in flight. Draining (SIGTERM) refuses new
work, lets every open session answer the frames in hand and close with 1001, and waits for
the predict requests in flight, each within the drain timeout.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Iterator
from typing import Protocol

from robocal.server.metrics import Metrics

ENDED_KEPT = 64  # ended sessions whose last calibration can still be fetched


class DrainableSession(Protocol):
    """What the registry needs of an open session (server/stream.py's StreamSession)."""

    async def drain(self, timeout: float) -> None:
        """Stop reading, answer the frames in hand, close with 1001; within ``timeout``."""


class SessionRegistry:
    def __init__(self, max_sessions: int, metrics: Metrics) -> None:
        self.max_sessions = max_sessions
        self.metrics = metrics
        # None: a session still in its handshake (it holds a max_sessions slot already).
        self._sessions: dict[str, DrainableSession | None] = {}
        self.draining = False
        self._predicts = 0  # /v1/predict requests in flight
        # The calibrations of sessions that ended, newest last, for
        # GET /v1/sessions/{id}/calibration (only the calibration is kept, not the session).
        self._ended: dict[str, object] = {}

    # -- stream sessions ----------------------------------------------------------------------

    @property
    def full(self) -> bool:
        return len(self._sessions) >= self.max_sessions

    @property
    def open(self) -> int:
        """Sessions past their handshake."""
        return sum(1 for s in self._sessions.values() if s is not None)

    def __len__(self) -> int:
        return len(self._sessions)

    @contextlib.contextmanager
    def slot(self, session_id: str) -> Iterator[None]:
        """Hold a max_sessions slot for a session from its handshake until it ends.

        Taken without an await between the caller's ``full`` check and here, so that a second
        client cannot overtake it.
        """
        self._sessions[session_id] = None
        self.metrics.open_sessions.set(len(self._sessions))
        try:
            yield
        finally:
            ended = self._sessions.pop(session_id, None)
            self.metrics.open_sessions.set(len(self._sessions))
            if getattr(ended, "cal", None) is not None:
                self._ended[session_id] = ended.cal  # type: ignore[union-attr]
                while len(self._ended) > ENDED_KEPT:
                    self._ended.pop(next(iter(self._ended)))

    def calibration_of(self, session_id: str) -> object | None:
        """The SessionCalibration of an open session past its handshake, or of one of the
        last ENDED_KEPT that ended; None for any other id."""
        session = self._sessions.get(session_id)
        if session is not None:
            return getattr(session, "cal", None)
        return self._ended.get(session_id)

    def admit(self, session_id: str, session: DrainableSession) -> None:
        """The session in a slot finished its handshake: it is drained on shutdown."""
        self._sessions[session_id] = session

    # -- predict requests ---------------------------------------------------------------------

    @contextlib.contextmanager
    def predict(self) -> Iterator[None]:
        """A /v1/predict request in flight: a drain waits for it."""
        self._predicts += 1
        try:
            yield
        finally:
            self._predicts -= 1

    # -- draining -----------------------------------------------------------------------------

    async def drain(self, timeout: float) -> None:
        """Refuse new work; drain every open session, then wait for the predicts in flight.

        Each within ``timeout``. A second call returns at once.
        """
        if self.draining:
            return
        self.draining = True
        await asyncio.gather(*(s.drain(timeout) for s in list(self._sessions.values()) if s),
                             return_exceptions=True)
        deadline = time.monotonic() + timeout
        while self._predicts and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
