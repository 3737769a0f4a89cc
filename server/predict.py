"""``POST /v1/predict``: one frame in, its result out (JSON or MessagePack).

Auth is the ``require_token`` dependency; every failure is a ProtocolError, answered by the
app's exception handler (server/http_io.py). An unexpected exception is logged and answered
as ``internal`` by the router's route class, so it never escapes into uvicorn.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Awaitable, Callable
from typing import Annotated

import msgpack
from fastapi import APIRouter, Depends
from fastapi.exceptions import HTTPException, RequestValidationError
from fastapi.responses import Response
from fastapi.routing import APIRoute
from pydantic import ValidationError
from starlette.requests import Request

from robocal.server.auth import require_token
from robocal.server.http_io import is_msgpack_body, read_body, respond, wants_msgpack
from robocal.server.prep import check_request
from robocal.server.runtime import Runtime, get_runtime
from robocal.wire.protocol import (
    ErrorCode,
    HttpError,
    PredictRequest,
    ProtocolError,
    Result,
    describe_validation_error,
    dump,
)

log = logging.getLogger("robocal.server")

# Base64 makes JSON bodies 4/3 the size of the same MessagePack body.
JSON_OVERHEAD = 4 / 3


class ProtocolRoute(APIRoute):
    """A route whose unexpected exceptions become ProtocolError(internal), logged once."""

    def get_route_handler(self) -> Callable[[Request], Awaitable[Response]]:
        handler = super().get_route_handler()

        async def run(request: Request) -> Response:
            try:
                return await handler(request)
            except (ProtocolError, HTTPException, RequestValidationError):
                raise
            except Exception as e:
                log.exception("%s failed", request.url.path)
                raise ProtocolError(ErrorCode.internal, "internal error") from e

        return run


router = APIRouter(route_class=ProtocolRoute)


def parse_request(body: bytes, is_msgpack: bool) -> PredictRequest:
    """A request body -> PredictRequest, or ProtocolError(bad_frame)."""
    try:
        if is_msgpack:
            obj = msgpack.unpackb(body, raw=False, strict_map_key=False)
            if not isinstance(obj, dict):
                raise ProtocolError(ErrorCode.bad_frame, "the body is a MessagePack map")
            return PredictRequest.model_validate(obj)
        return PredictRequest.model_validate_json(body)
    except ValidationError as e:
        raise ProtocolError(ErrorCode.bad_frame, describe_validation_error(e)) from e
    except (ValueError, msgpack.UnpackException) as e:
        raise ProtocolError(ErrorCode.bad_frame, f"undecodable body: {e}") from e


@router.post(
    "/v1/predict", tags=["v1"], response_model=Result, response_model_exclude_none=True,
    dependencies=[Depends(require_token)],
    summary="One frame in, its result out (JSON or MessagePack)",
    description="The body is a frame's fields plus `sensor` and `world_up` (schema "
                "PredictRequest), as `application/json` (array data base64) or "
                "`application/msgpack`. The answer is the stream's `result` map, in the "
                "type `Accept` names (JSON by default). Errors: 400 bad input, 401 bad "
                "token, 413 too large, 503 not ready or overloaded (with Retry-After).\n\n"
                "A body from a file, for curl: `python -m robocal.server.predict_body "
                "cloud.npy > frame.json`, then `curl -s -H 'Content-Type: application/json' "
                "--data @frame.json localhost:8000/v1/predict`.",
    responses={400: {"model": HttpError}, 401: {"model": HttpError},
               413: {"model": HttpError}, 500: {"model": HttpError},
               503: {"model": HttpError}},
    openapi_extra={"requestBody": {"required": True, "content": {
        t: {"schema": {"$ref": "#/components/schemas/PredictRequest"}}
        for t in ("application/json", "application/msgpack")}}})
async def predict(request: Request, runtime: Annotated[Runtime, Depends(get_runtime)]
                  ) -> Response:
    runtime.frames.check_accepting()
    is_msgpack = is_msgpack_body(request)
    limit = runtime.settings.max_message_bytes
    body = await read_body(request, limit if is_msgpack else int(limit * JSON_OVERHEAD) + 4096)
    t_received = time.perf_counter()  # the start of total_ms: the body is in
    runtime.metrics.frames_in.labels("predict").inc()
    req = parse_request(body, is_msgpack)
    # The sensor's LUT (a request may carry a whole one) is built in the decode pool.
    checked = await runtime.service.run_in_pool(check_request, req, runtime.limits)
    result = await runtime.frames.predict(checked, t_received)
    runtime.metrics.frames_answered.labels("predict").inc()
    return respond(request, dump(result) if wants_msgpack(request)
                   else result.model_dump(mode="json", exclude_none=True))

