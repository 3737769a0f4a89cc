"""``Runtime``: what one app instance runs, and its life cycle.

It puts the parts together: settings, metrics, the model (``Service``), the session registry,
the recorder and the frame path, and starts, drains and stops them in order. The routers reach
it through ``get_runtime`` (a FastAPI dependency); readiness as /readyz reports it is here.
"""

from __future__ import annotations

import asyncio
import logging

from starlette.requests import HTTPConnection

import robocal
from robocal.server.frames import FramePath
from robocal.server.metrics import Metrics
from robocal.server.prep import PrepLimits
from robocal.server.recorder import Recorder
from robocal.server.service import Service
from robocal.server.sessions import SessionRegistry
from robocal.server.settings import Settings
from robocal.wire.protocol import Limits

log = logging.getLogger("robocal.server")

SERVER_NAME = f"robocal/{robocal.__version__}"


class Runtime:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.metrics = Metrics()
        # The largest array a frame or hello may decode to: a float32 cloud of max_points
        # (a LUT is 8 bytes a pixel, depth 2); compressed data never decodes past it.
        self.limits = PrepLimits(max_points=settings.max_points,
                                 max_array_bytes=settings.max_points * 12)
        self.service = Service(settings, self.metrics)
        self.sessions = SessionRegistry(settings.max_sessions, self.metrics)
        # --record: every validated frame and its answer into a dataset (server/recorder.py).
        self.recorder = Recorder(settings.record_dir, self.limits, settings.record_queue) \
            if settings.record_dir is not None else None
        self.frames = FramePath(settings, self.metrics, self.limits, self.service,
                                self.sessions, self.recorder)

    # -- life cycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Start loading the model (in the background) and the recorder; returns at once."""
        await self.service.start(on_loaded=self._on_loaded)
        if self.recorder is not None:
            self.recorder.start()

    def _on_loaded(self, service: Service) -> None:
        if self.recorder is not None:
            self.recorder.set_model(service.detector.profile,
                                    {"server": SERVER_NAME,
                                     "model": service.model_info.model_dump()})
        self.metrics.ready.set(1 if self.ready else 0)

    async def drain(self) -> None:
        """SIGTERM: refuse new work, answer the frames in hand, close sessions with 1001."""
        if self.sessions.draining:
            return
        self.metrics.ready.set(0)
        log.info("draining: %d sessions, %d frames queued", len(self.sessions),
                 self.service.depth)
        await self.sessions.drain(self.settings.drain_timeout_s)

    async def stop(self) -> None:
        await self.service.stop()
        if self.recorder is not None:  # after the worker: its last answers are queued
            await asyncio.to_thread(self.recorder.close, self.settings.drain_timeout_s)

    # -- what it says about itself ------------------------------------------------------------

    @property
    def ready(self) -> bool:
        """The model is loaded and warm, and the server is not draining."""
        return self.service.loaded and not self.sessions.draining

    @property
    def status(self) -> str:
        """/readyz's status: ready, draining, failed or loading."""
        if self.ready:
            return "ready"
        if self.sessions.draining:
            return "draining"
        return "failed" if self.service.failure else "loading"

    def wire_limits(self) -> Limits:
        return Limits(max_message_bytes=self.settings.max_message_bytes,
                      max_points=self.settings.max_points)


def get_runtime(conn: HTTPConnection) -> Runtime:
    """The app's Runtime (create_app puts it in app.state): a dependency of every route."""
    return conn.app.state.runtime
