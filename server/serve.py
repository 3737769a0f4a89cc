"""Running the app under uvicorn, with the protocol's shutdown (``robocal serve``).

On SIGTERM (or Ctrl-C) the server stops accepting connections, answers the frames in hand,
closes every WebSocket with 1001, stops the worker and exits 0. Stock uvicorn would close
WebSockets with 1012 straight away and then re-raise the signal (so the process dies of it);
``DrainingServer`` drains first and exits normally.
"""

from __future__ import annotations

import logging
import signal
from types import FrameType

import uvicorn
from fastapi import FastAPI
from robocal.server.app import create_app
from robocal.server.service import Service
from robocal.server.settings import Settings

log = logging.getLogger("robocal.server")

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class DrainingServer(uvicorn.Server):
    def __init__(self, config: uvicorn.Config, service: Service,
                 exit_on_model_failure: bool = False) -> None:
        super().__init__(config)
        self.service = service
        # A process whose model cannot load should exit (non-zero) for its supervisor to see;
        # an embedded server (tests) stays up and reports the failure on /readyz.
        self.exit_on_model_failure = exit_on_model_failure

    async def on_tick(self, counter: int) -> bool:
        if self.exit_on_model_failure and self.service.failure is not None:
            log.error("exiting: %s", self.service.failure)
            return True
        return await super().on_tick(counter)

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        super().handle_exit(sig, frame)
        # uvicorn re-raises captured signals after shutdown, which with the default handler
        # kills the process (exit 143). A drained SIGTERM is a clean exit: 0.
        if sig == signal.SIGTERM and sig in self._captured_signals:
            self._captured_signals.remove(sig)

    async def shutdown(self, sockets: list | None = None) -> None:
        for server in self.servers:  # stop accepting before draining, not after
            server.close()
        try:
            await self.service.drain()
        except Exception:
            log.exception("drain failed")
        await super().shutdown(sockets)


def uvicorn_config(app: FastAPI, settings: Settings, **overrides: object) -> uvicorn.Config:
    """uvicorn's settings for the app: the WebSocket message limit is the protocol's."""
    kw: dict = dict(
        host=settings.host, port=settings.port, log_level=settings.log_level,
        ws_max_size=settings.max_message_bytes,  # over it: close 1009 (PROTOCOL.md)
        ws_ping_interval=20.0, ws_ping_timeout=20.0,
        timeout_graceful_shutdown=int(settings.drain_timeout_s) + 5,
        lifespan="on", access_log=False,
        log_config=None,  # keep the process's logging (configured in run())
    )
    kw.update(overrides)
    return uvicorn.Config(app, **kw)


def make_server(settings: Settings, exit_on_model_failure: bool = False,
                **overrides: object) -> DrainingServer:
    app = create_app(settings)
    return DrainingServer(uvicorn_config(app, settings, **overrides), app.state.service,
                          exit_on_model_failure)


def run(settings: Settings) -> int:
    """Serve until SIGTERM/SIGINT; the exit code: 0, or 1 if the model failed to load."""
    logging.basicConfig(level=settings.log_level.upper(), format=LOG_FORMAT)
    server = make_server(settings, exit_on_model_failure=True)
    log.info("robocal server on http://%s:%d (checkpoint %s, device %s, token %s)",
             settings.host, settings.port, settings.checkpoint or "shipped",
             settings.device, "set" if settings.token else "none")
    server.run()
    return 1 if server.service.failure is not None else 0
