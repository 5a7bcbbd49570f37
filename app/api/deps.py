"""Authentication as a dependency: bearer tokens (``app.api.tokens``) with roles
viewer < operator < admin.

Tokens come from ``TRUSSALIGN_VIEWER_TOKEN``, ``TRUSSALIGN_OPERATOR_TOKEN``,
``TRUSSALIGN_ADMIN_TOKEN`` or the config's ``[auth]``; without an operator token one is
generated (and printed by ``trussalign serve``). Browsers, which cannot set headers on
``<img>`` and WebSockets, may pass ``?token=`` instead.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket
from fastapi.security import APIKeyQuery, HTTPBearer

from app.api.hub import FrameHub
from app.api.tokens import Principal, Role
from app.station import Station


def token_of(headers, query) -> str | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return query.get("token")


BEARER = HTTPBearer(auto_error=False, description="Authorization: Bearer <token>")
QUERY_TOKEN = APIKeyQuery(name="token", auto_error=False,
                          description="?token=<token>, for browsers (images, WebSockets)")


def require(role: Role):
    """A dependency that admits tokens of ``role`` or higher: 401 without, 403 below it.

    It is ``async`` on purpose: it runs on the event loop, never waiting for a place in the
    thread pool that slow routes may fill (the e-stop depends on it)."""

    async def dependency(request: Request, _bearer=Depends(BEARER), _query=Depends(QUERY_TOKEN)) -> Principal:
        # BEARER and QUERY_TOKEN document the two ways in OpenAPI; the token is read here.
        principal = request.app.state.tokens.principal(token_of(request.headers, request.query_params))
        if principal.role < role:
            raise HTTPException(403, f"this needs the {role.name.lower()} role; the token is {principal.role.name.lower()}")
        return principal

    return dependency


async def ws_refuse(ws: WebSocket, code: int, reason: str, subprotocol: str | None = None) -> None:
    """Refuse a WebSocket with a close code the page can read (4401 no or unknown token,
    4403 not allowed): accepted first, since a close before the handshake reaches the
    browser only as an HTTP 403 without the code."""
    await ws.accept(subprotocol=subprotocol)
    await ws.close(code=code, reason=reason[:120])


def ws_principal(ws: WebSocket, role: Role) -> Principal:
    principal = ws.app.state.tokens.principal(token_of(ws.headers, ws.query_params))
    if principal.role < role:
        raise HTTPException(403, f"this needs the {role.name.lower()} role")
    return principal


Viewer = Annotated[Principal, Depends(require(Role.VIEWER))]
Operator = Annotated[Principal, Depends(require(Role.OPERATOR))]
Admin = Annotated[Principal, Depends(require(Role.ADMIN))]


async def get_station(request: Request) -> Station:
    # async, as every dependency here: a sync one would wait for a thread of the pool.
    return request.app.state.station


StationDep = Annotated[Station, Depends(get_station)]


async def get_hub(request: Request) -> FrameHub:
    return request.app.state.hub


HubDep = Annotated[FrameHub, Depends(get_hub)]
