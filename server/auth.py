"""Authentication: the bearer token, where the server has one configured (PROTOCOL.md).

HTTP routes take ``require_token`` as a dependency: ``Authorization: Bearer <token>`` or
``?token=``, else ProtocolError(unauthorized), which the app's handler answers with 401. The
WebSocket keeps its own three ways (those two and ``token`` in hello) in server/stream.py,
with ``bearer_token`` and ``token_ok`` from here.
"""

from __future__ import annotations

import hmac
from collections.abc import Mapping
from typing import Annotated

from fastapi import Depends
from starlette.requests import Request

from robocal.server.runtime import Runtime, get_runtime
from robocal.wire.protocol import ErrorCode, ProtocolError


def bearer_token(headers: Mapping[str, str], query: Mapping[str, str]) -> str | None:
    """The token a request or upgrade carries: the Authorization header's, else ?token=."""
    auth = headers.get("authorization")
    if auth and auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return query.get("token")


def token_ok(given: str | None, expected: str) -> bool:
    """Constant-time comparison: the time taken says nothing about the token."""
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())


def require_token(request: Request, runtime: Annotated[Runtime, Depends(get_runtime)]
                  ) -> None:
    """A FastAPI dependency: raises ProtocolError(unauthorized) for a missing or wrong token."""
    expected = runtime.settings.token_value()
    if expected is not None and not token_ok(bearer_token(request.headers,
                                                          request.query_params), expected):
        raise ProtocolError(ErrorCode.unauthorized, "missing or wrong token")
