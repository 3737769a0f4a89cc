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

from robocal.server.auth import require_token
from robocal.server.http_io import respond
from robocal.server.results import fused_of
from robocal.server.runtime import Runtime, get_runtime
from robocal.server.sessions import ENDED_KEPT
from robocal.wire.protocol import ErrorCode, Fused, ProtocolError

router = APIRouter()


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
    return respond(request, fused_of(cal).model_dump(mode="json", exclude_none=True))
