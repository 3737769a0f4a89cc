"""HTTP bodies in and out, and the protocol's errors as HTTP answers.

A response uses the type the request's ``Accept`` names (MessagePack or JSON, JSON by
default); a request body is read with a size limit. ``install_error_handlers`` registers the
mapping of ProtocolError to its status (400, 401, 413, 503 with Retry-After, 500) and the
``{"code", "message"}`` body, counted in the error metrics.
"""

from __future__ import annotations

from typing import Any

import msgpack
from fastapi import FastAPI
from fastapi.responses import JSONResponse, Response
from starlette.requests import Request

from robocal.server.runtime import get_runtime
from robocal.wire.protocol import ErrorCode, HttpError, ProtocolError

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")


def wants_msgpack(request: Request) -> bool:
    accept = request.headers.get("accept", "")
    return any(t in accept for t in MSGPACK_TYPES)


def is_msgpack_body(request: Request) -> bool:
    ctype = request.headers.get("content-type", "application/json").split(";")[0]
    return ctype.strip().lower() in MSGPACK_TYPES


def respond(request: Request, body: dict[str, Any], status: int = 200,
            headers: dict[str, str] | None = None) -> Response:
    """``body`` as MessagePack if the request accepts it, else JSON."""
    if wants_msgpack(request):
        return Response(msgpack.packb(body, use_bin_type=True), status_code=status,
                        media_type="application/msgpack", headers=headers)
    return JSONResponse(body, status_code=status, headers=headers)


async def read_body(request: Request, limit: int) -> bytes:
    """The request body, refused with too_large as soon as it passes ``limit`` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ProtocolError(ErrorCode.too_large, f"body of {declared} bytes exceeds {limit}")
    chunks, n = [], 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > limit:
            raise ProtocolError(ErrorCode.too_large, f"body exceeds {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


async def protocol_error_response(request: Request, e: ProtocolError) -> Response:
    """The exception handler of ProtocolError: its status, code and message."""
    runtime = get_runtime(request)
    runtime.metrics.error(e.code)
    headers = None
    if e.http_status == 503:
        headers = {"Retry-After": str(runtime.settings.retry_after_s)}
    return respond(request, HttpError(code=e.code, message=e.message).model_dump(mode="json"),
                   e.http_status, headers)


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ProtocolError, protocol_error_response)  # type: ignore[arg-type]
