"""``GET /v1/sessions/{id}/calibration``: a session's latest fused calibration (an addition to
protocol v1, docs/protocol-additions.md).

For a drawing app whose frames reach the server through someone else (``robocal relay``): it
knows the session id (the relay prints it; the welcome carries it) and fetches the same
``Fused`` the session's last result carried. Open sessions and the last few that ended
(server/sessions.py keeps them) are found; any other id is 404 ``not_found``. Same token as
the other routes; JSON or MessagePack by ``Accept``.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from fastapi.responses import Response
from starlette.requests import Request

from robocal.geometry.transforms import T_to_list
from robocal.server.auth import require_token
from robocal.server.http_io import respond
from robocal.server.results import UNKNOWN_SIGMA_T_M, UNKNOWN_SIGMA_YAW_DEG
from robocal.server.runtime import Runtime, get_runtime
from robocal.server.sessions import ENDED_KEPT
from robocal.wire.protocol import ErrorCode, Fused, ProtocolError

router = APIRouter()


def session_fused(cal) -> Fused:  # noqa: ANN001 - server/calibration.py's SessionCalibration
    """The session's fused calibration now, as its next result would carry it."""
    est, status = cal.fused, cal.status
    if est is not None and status != "searching":
        return Fused(T_map_world=T_to_list(est.T_map_world), status=status, frames=est.frames,
                     inliers=est.inliers, sigma_t_m=est.sigma_t_m,
                     sigma_yaw_deg=est.sigma_yaw_deg)
    sigmas = (UNKNOWN_SIGMA_T_M, UNKNOWN_SIGMA_YAW_DEG) if est is None else \
        (est.sigma_t_m, est.sigma_yaw_deg)
    return Fused(status="searching", frames=len(cal), inliers=0 if est is None else est.inliers,
                 sigma_t_m=sigmas[0], sigma_yaw_deg=sigmas[1])


@router.get("/v1/sessions/{session_id}/calibration", tags=["v1"], response_model=Fused,
            dependencies=[Depends(require_token)],
            summary="A stream session's latest fused calibration",
            responses={401: {"description": "missing or wrong token"},
                       404: {"description": f"no such session (open, or among the last "
                                            f"{ENDED_KEPT} ended)"}})
async def session_calibration(session_id: str, request: Request,
                              runtime: Annotated[Runtime, Depends(get_runtime)]) -> Response:
    cal = runtime.sessions.calibration_of(session_id)
    if cal is None:
        raise ProtocolError(ErrorCode.not_found, f"no session {session_id!r}")
    return respond(request, session_fused(cal).model_dump(mode="json", exclude_none=True))
