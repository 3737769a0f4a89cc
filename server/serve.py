"""Running the app under uvicorn, with the protocol's shutdown (``robocal serve``).

On SIGTERM (or Ctrl-C) the server stops accepting connections, answers the frames in hand,
closes every WebSocket with 1001, stops the worker and exits 0. Stock uvicorn would close
WebSockets with 1012 straight away and then re-raise the signal (so the process dies of it);
``DrainingServer`` drains first and exits normally.

Before anything is loaded, ``preflight`` checks what a user may have got wrong: the port
taken (``robocal.ports.check_port_free``, a bind test), the checkpoint missing or not a torch
archive, ``--record`` not a dataset. Each is a ``robocal.errors.UsageError`` with one line,
as is a checkpoint that only the model's loading finds unusable (``run`` raises it once the
server has stopped).
"""

from __future__ import annotations

import logging
import signal
import zipfile
from pathlib import Path
from types import FrameType

import uvicorn
from fastapi import FastAPI

from robocal.errors import UsageError
from robocal.ports import check_port_free
from robocal.server.app import create_app
from robocal.server.recorder import check_record_dir
from robocal.server.runtime import Runtime
from robocal.server.settings import Settings

log = logging.getLogger("robocal.server")

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class DrainingServer(uvicorn.Server):
    def __init__(self, config: uvicorn.Config, runtime: Runtime,
                 exit_on_model_failure: bool = False) -> None:
        super().__init__(config)
        self.runtime = runtime
        # A process whose model cannot load should exit (non-zero) for its supervisor to see;
        # an embedded server (tests) stays up and reports the failure on /readyz.
        self.exit_on_model_failure = exit_on_model_failure

    async def on_tick(self, counter: int) -> bool:
        if self.exit_on_model_failure and self.runtime.service.failure is not None:
            log.error("exiting: %s", self.runtime.service.failure)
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
            await self.runtime.drain()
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
    return DrainingServer(uvicorn_config(app, settings, **overrides), app.state.runtime,
                          exit_on_model_failure)


def check_checkpoint(path: Path | None) -> None:
    """Raises UsageError for a missing checkpoint or one that is not a torch archive.

    Cheap (no torch): the file is there and is a zip archive with a pickle and intact data,
    which torch.save writes. Whether it holds a detector only loading tells; a checkpoint
    that fails there ends the server with the same kind of one-line error (see ``run``).
    None: the shipped weights, which must be there.
    """
    if path is None:
        from robocal.model.detector import DEFAULT_WEIGHTS

        if not DEFAULT_WEIGHTS.is_file():
            raise UsageError(f"no shipped weights at {DEFAULT_WEIGHTS}: pass --checkpoint "
                             "(or ROBOCAL_CHECKPOINT)")
        return
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"checkpoint not found: {path}")
    try:
        with zipfile.ZipFile(path) as z:
            if not any(n == "data.pkl" or n.endswith("/data.pkl") for n in z.namelist()):
                raise UsageError(f"{path}: not a checkpoint (no torch data in it)")
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise UsageError(f"{path}: not a checkpoint (unreadable: {e})") from e
    if bad is not None:
        raise UsageError(f"{path}: a corrupt checkpoint ({bad} is damaged)")


def preflight(settings: Settings) -> None:
    """What must hold before anything is loaded; raises UsageError (one line) otherwise.

    In this order: the port is free, the checkpoint is there and readable, the record
    directory is a dataset or empty.
    """
    check_port_free(settings.host, settings.port)
    check_checkpoint(settings.checkpoint)
    if settings.record_dir is not None:
        try:
            check_record_dir(settings.record_dir)
        except ValueError as e:
            raise UsageError(str(e)) from e


def run(settings: Settings) -> int:
    """Serve until SIGTERM/SIGINT; the exit code: 0, or 1 if the model failed to load.

    Raises UsageError (before loading anything, see ``preflight``) for a taken port or a
    missing or unreadable checkpoint, and after the server stopped for a checkpoint that the
    model's loading found unusable.
    """
    preflight(settings)
    logging.basicConfig(level=settings.log_level.upper(), format=LOG_FORMAT)
    server = make_server(settings, exit_on_model_failure=True)
    log.info("robocal server on http://%s:%d (checkpoint %s, device %s, token %s)",
             settings.host, settings.port, settings.checkpoint or "shipped",
             settings.device, "set" if settings.token else "none")
    server.run()
    failure = server.runtime.service.failure_exc
    if isinstance(failure, UsageError):
        raise UsageError(str(failure)) from failure
    return 1 if failure is not None else 0
