"""Health and description routes: ``/healthz``, ``/readyz``, ``/metrics``, ``/v1/info``."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, Response

import robocal
from robocal.geometry.sensors import PRESETS
from robocal.server import metrics as metrics_mod
from robocal.server.runtime import SERVER_NAME, Runtime, get_runtime
from robocal.wire.codecs import CODECS
from robocal.wire.protocol import PROTOCOL_VERSION, Info

router = APIRouter()
RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


@router.get("/healthz", tags=["health"], summary="Liveness: 200 while the process serves")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", tags=["health"], summary="Readiness: 200 once the model is warm",
            responses={503: {"description": "loading, failed, or draining"}})
async def readyz(runtime: RuntimeDep) -> Response:
    body: dict[str, Any] = {"sessions": runtime.sessions.open,
                            "queue_depth": runtime.service.depth}
    if runtime.ready:
        body.update(status="ready", model=runtime.service.model_info.model_dump())
        return JSONResponse(body)
    body["status"] = runtime.status
    if runtime.service.failure:
        body["error"] = runtime.service.failure
    return JSONResponse(body, status_code=503,
                        headers={"Retry-After": str(runtime.settings.retry_after_s)})


@router.get("/metrics", tags=["health"], summary="Prometheus metrics (text format)",
            response_class=Response)
async def metrics(runtime: RuntimeDep) -> Response:
    return Response(runtime.metrics.render(), media_type=metrics_mod.CONTENT_TYPE)


@router.get("/v1/info", tags=["v1"], response_model=Info,
            summary="Version, protocol, model, robot profile, limits")
async def info(runtime: RuntimeDep) -> dict[str, Any]:
    service = runtime.service
    return {
        "server": SERVER_NAME, "version": robocal.__version__, "protocol": PROTOCOL_VERSION,
        "model": service.model_info.model_dump() if service.model_info else None,
        "robot": service.detector.profile.to_dict() if service.detector is not None else None,
        "limits": runtime.wire_limits().model_dump(), "codecs": sorted(CODECS),
        "sensor_presets": sorted(PRESETS), "ready": runtime.ready,
    }
