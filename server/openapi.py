"""The OpenAPI document: FastAPI's, plus the schemas of the stream's messages.

The WebSocket ``/v1/stream`` has no place in OpenAPI, so its messages (and the predict
body, which the route reads by hand) are added as component schemas.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel

from robocal.wire.protocol import (
    Bye,
    Error,
    Frame,
    Hello,
    HttpError,
    PredictRequest,
    Reset,
    Result,
    Welcome,
)

DOCUMENTED = (PredictRequest, Hello, Frame, Reset, Bye, Welcome, Result, Error, HttpError)


def schemas(*models: type[BaseModel]) -> dict[str, Any]:
    """OpenAPI component schemas of models (and everything they reference)."""
    out: dict[str, Any] = {}
    for m in models:
        s = m.model_json_schema(ref_template="#/components/schemas/{model}")
        out.update(s.pop("$defs", {}))
        out[s.get("title", m.__name__)] = s
    return out


def install_openapi(app: FastAPI) -> None:
    """Make ``app.openapi()`` (and /openapi.json) include the protocol's messages."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version,
                                 description=app.description, routes=app.routes)
            schema.setdefault("components", {}).setdefault("schemas", {}).update(
                schemas(*DOCUMENTED))
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
