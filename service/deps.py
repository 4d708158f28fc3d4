"""Annotated dependencies: the app state and admin authentication."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import APIError
from .state import AppState

_bearer = HTTPBearer(auto_error=False)


async def get_state(request: Request) -> AppState:
    # async: FastAPI calls a plain def dependency in a worker thread, a hop per request for a lookup
    state = getattr(request.app.state, "calidet", None)
    if state is None:
        raise APIError(503, "not_ready", "the model bundle is not loaded yet", {"Retry-After": "1"})
    return state


State = Annotated[AppState, Depends(get_state)]


def require_admin(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    token = request.app.state.settings.admin_token
    if not token:
        raise APIError(
            403, "admin_disabled", "admin endpoints are disabled: set CALIDET_ADMIN_TOKEN to enable them"
        )
    if creds is None or creds.scheme.lower() != "bearer":
        raise APIError(
            401,
            "unauthorized",
            "admin endpoint: send 'Authorization: Bearer <token>'",
            {"WWW-Authenticate": "Bearer"},
        )
    if not hmac.compare_digest(creds.credentials.encode(), token.encode()):
        raise APIError(401, "unauthorized", "admin endpoint: wrong token", {"WWW-Authenticate": "Bearer"})


Admin = Annotated[None, Depends(require_admin)]
