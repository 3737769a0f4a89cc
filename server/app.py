"""The app factory: ``create_app(settings)``.

    from robocal.server.app import create_app
    from robocal.server.settings import Settings
    app = create_app(Settings(checkpoint="model.pt"))   # then serve it (server/serve.py)

It makes the app's ``Runtime`` (server/runtime.py), includes the routers (health, predict,
stream), registers the ProtocolError handlers and the OpenAPI document. The lifespan starts
the runtime (the model loads and warms up in the inference worker while /healthz already
answers and /readyz says 503) and stops it: the worker finishes what it holds. Draining on
SIGTERM happens before that, in server/serve.py, because uvicorn closes WebSockets itself
(with 1012) before the lifespan's shutdown runs.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator

from fastapi import FastAPI

import robocal
from robocal.server import health, predict, session_http, stream
from robocal.server.http_io import install_error_handlers
from robocal.server.openapi import install_openapi
from robocal.server.runtime import Runtime
from robocal.server.settings import Settings


def create_app(settings: Settings | None = None) -> FastAPI:
    """A FastAPI app serving ``settings`` (default: Settings(), from the environment).

    ``app.state.runtime`` is its Runtime; nothing runs until the lifespan starts it.
    """
    runtime = Runtime(settings or Settings())

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await runtime.start()
        try:
            yield
        finally:
            await runtime.stop()

    app = FastAPI(title="robocal server", version=robocal.__version__, lifespan=lifespan,
                  description="Marker-less headset-to-robot calibration from depth frames. "
                              "Wire protocol v1: PROTOCOL.md. The WebSocket `/v1/stream` "
                              "carries the messages whose schemas are listed below "
                              "(Hello, Frame, Reset, Bye; Welcome, Result, Error).")
    app.state.runtime = runtime
    app.include_router(health.router)
    app.include_router(predict.router)
    app.include_router(stream.router)
    app.include_router(session_http.router)
    install_error_handlers(app)
    install_openapi(app)
    return app
