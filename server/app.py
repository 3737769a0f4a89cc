"""The FastAPI app: ``create_app(settings)``, its lifespan, and the HTTP endpoints.

    from robocal.server.app import create_app
    from robocal.server.settings import Settings
    app = create_app(Settings(checkpoint="model.pt"))   # then serve it (server/serve.py)

The lifespan starts the service (the model loads and warms up in the inference worker while
/healthz already answers and /readyz says 503) and stops it: the worker finishes what it
holds. Draining on SIGTERM happens before that, in server/serve.py, because uvicorn closes
WebSockets itself (with 1012) before the lifespan's shutdown runs.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import AsyncIterator
from typing import Any

import msgpack
from fastapi import FastAPI, Request, WebSocket
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ValidationError
from robocal.server import metrics as metrics_mod
from robocal.server.prep import check_frame, predict_world_up, resolve_sensor
from robocal.server.service import Service
from robocal.server.settings import Settings
from robocal.server.stream import bearer_token, stream_endpoint, token_ok

import robocal
from robocal.wire.protocol import (
    Bye,
    Error,
    ErrorCode,
    Frame,
    Hello,
    HttpError,
    Info,
    PredictRequest,
    ProtocolError,
    Reset,
    Result,
    Welcome,
    describe_validation_error,
    dump,
)

log = logging.getLogger("robocal.server")

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
# Base64 makes JSON bodies 4/3 the size of the same MessagePack body.
JSON_OVERHEAD = 4 / 3


def _wants_msgpack(request: Request) -> bool:
    accept = request.headers.get("accept", "")
    return any(t in accept for t in MSGPACK_TYPES)


def _respond(request: Request, body: dict[str, Any], status: int = 200,
             headers: dict[str, str] | None = None) -> Response:
    if _wants_msgpack(request):
        return Response(msgpack.packb(body, use_bin_type=True), status_code=status,
                        media_type="application/msgpack", headers=headers)
    return JSONResponse(body, status_code=status, headers=headers)


def _error_response(request: Request, service: Service, e: ProtocolError) -> Response:
    service.metrics.error(e.code)
    headers = None
    if e.http_status == 503:
        headers = {"Retry-After": str(service.settings.retry_after_s)}
    return _respond(request, HttpError(code=e.code, message=e.message).model_dump(mode="json"),
                    e.http_status, headers)


async def _read_body(request: Request, limit: int) -> bytes:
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


def _schemas(*models: type[BaseModel]) -> dict[str, Any]:
    """OpenAPI component schemas of models (and everything they reference)."""
    out: dict[str, Any] = {}
    for m in models:
        s = m.model_json_schema(ref_template="#/components/schemas/{model}")
        out.update(s.pop("$defs", {}))
        out[s.get("title", m.__name__)] = s
    return out


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    service = Service(settings)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await service.start()
        try:
            yield
        finally:
            await service.stop()

    app = FastAPI(title="robocal server", version=robocal.__version__, lifespan=lifespan,
                  description="Marker-less headset-to-robot calibration from depth frames. "
                              "Wire protocol v1: PROTOCOL.md. The WebSocket `/v1/stream` "
                              "carries the messages whose schemas are listed below "
                              "(Hello, Frame, Reset, Bye; Welcome, Result, Error).")
    app.state.service = service

    def authorise(request: Request) -> None:
        expected = settings.token_value()
        given = bearer_token(request.headers, request.query_params)
        if expected is not None and not token_ok(given, expected):
            raise ProtocolError(ErrorCode.unauthorized, "missing or wrong token")

    @app.get("/healthz", tags=["health"], summary="Liveness: 200 while the process serves")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"], summary="Readiness: 200 once the model is warm",
             responses={503: {"description": "loading, failed, or draining"}})
    async def readyz() -> Response:
        body: dict[str, Any] = {"sessions": sum(1 for s in service.sessions.values() if s),
                                "queue_depth": service.worker.depth if service.worker else 0}
        if service.ready:
            body.update(status="ready", model=service.model_info.model_dump())
            return JSONResponse(body)
        status = "draining" if service.draining else ("failed" if service.failure
                                                      else "loading")
        body["status"] = status
        if service.failure:
            body["error"] = service.failure
        return JSONResponse(body, status_code=503,
                            headers={"Retry-After": str(settings.retry_after_s)})

    @app.get("/metrics", tags=["health"], summary="Prometheus metrics (text format)",
             response_class=Response)
    async def metrics() -> Response:
        return Response(service.metrics.render(), media_type=metrics_mod.CONTENT_TYPE)

    @app.get("/v1/info", tags=["v1"], response_model=Info,
             summary="Version, protocol, model, robot profile, limits")
    async def info() -> dict[str, Any]:
        return service.info()

    @app.post(
        "/v1/predict", tags=["v1"], response_model=Result, response_model_exclude_none=True,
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
    async def predict(request: Request) -> Response:
        t_received = time.perf_counter()
        try:
            authorise(request)
            service.check_accepting()
            ctype = request.headers.get("content-type", "application/json").split(";")[0]
            is_msgpack = ctype.strip().lower() in MSGPACK_TYPES
            limit = settings.max_message_bytes
            body = await _read_body(request, limit if is_msgpack else
                                    int(limit * JSON_OVERHEAD) + 4096)
            t_received = time.perf_counter()
            service.metrics.frames_in.labels("predict").inc()
            try:
                if is_msgpack:
                    obj = msgpack.unpackb(body, raw=False, strict_map_key=False)
                    if not isinstance(obj, dict):
                        raise ProtocolError(ErrorCode.bad_frame, "the body is a MessagePack map")
                    req = PredictRequest.model_validate(obj)
                else:
                    req = PredictRequest.model_validate_json(body)
            except ValidationError as e:
                raise ProtocolError(ErrorCode.bad_frame, describe_validation_error(e)) from e
            except (ValueError, msgpack.UnpackException) as e:
                raise ProtocolError(ErrorCode.bad_frame, f"undecodable body: {e}") from e
            # The sensor's LUT (a request may carry a whole one) is built in the decode pool.
            checked = await service.run_in_pool(_check_request, req, service)
            result = await service.predict(checked, t_received)
        except ProtocolError as e:
            return _error_response(request, service, e)
        except Exception:
            log.exception("predict failed")
            return _error_response(request, service,
                                   ProtocolError(ErrorCode.internal, "internal error"))
        service.metrics.frames_answered.labels("predict").inc()
        return _respond(request, result.model_dump(mode="json", exclude_none=True)
                        if not _wants_msgpack(request) else dump(result))

    @app.websocket("/v1/stream")
    async def stream(ws: WebSocket) -> None:
        await stream_endpoint(ws, service)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version,
                                 description=app.description, routes=app.routes)
            schema.setdefault("components", {}).setdefault("schemas", {}).update(
                _schemas(PredictRequest, Hello, Frame, Reset, Bye, Welcome, Result,
                         Error, HttpError))
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def _check_request(req: PredictRequest, service: Service) -> Any:
    """The request's sensor (if any) and its frame's checks, as a stream session's."""
    sensor = None
    if req.sensor is not None:
        try:
            sensor = resolve_sensor(req.sensor, service.limits)
        except ValueError as e:
            raise ProtocolError(ErrorCode.bad_frame, f"sensor: {e}", req.seq) from e
    return check_frame(req, sensor, predict_world_up(req), service.limits)
