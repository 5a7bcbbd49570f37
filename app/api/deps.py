"""Authentication as a dependency: bearer tokens with roles viewer < operator < admin.

Tokens come from ``TRUSSALIGN_VIEWER_TOKEN``, ``TRUSSALIGN_OPERATOR_TOKEN``,
``TRUSSALIGN_ADMIN_TOKEN`` or the config's ``[auth]``; without an operator token one is
generated (and printed by ``trussalign serve``). Browsers, which cannot set headers on
``<img>`` and WebSockets, may pass ``?token=`` instead.
"""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from enum import IntEnum
from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket

from app.config import AuthConfig
from app.station import Station


class Role(IntEnum):
    VIEWER = 1
    OPERATOR = 2
    ADMIN = 3


@dataclass(frozen=True)
class Principal:
    role: Role

    @property
    def name(self) -> str:
        return self.role.name.lower()


@dataclass
class Tokens:
    by_token: dict[str, Role]
    generated_operator: str | None = None

    @classmethod
    def from_env(cls, auth: AuthConfig) -> "Tokens":
        found: dict[str, Role] = {}
        generated = None
        for role in Role:
            token = os.environ.get(f"TRUSSALIGN_{role.name}_TOKEN") or getattr(auth, f"{role.name.lower()}_token")
            if not token and role == Role.OPERATOR:
                token = generated = secrets.token_urlsafe(18)
            if token:
                found[token] = max(role, found.get(token, role))
        return cls(found, generated)

    def principal(self, token: str | None) -> Principal:
        if not token:
            raise HTTPException(401, "a bearer token is required (Authorization: Bearer <token>)",
                                headers={"WWW-Authenticate": "Bearer"})
        role = next((r for t, r in self.by_token.items() if secrets.compare_digest(t, token)), None)
        if role is None:
            raise HTTPException(401, "unknown token", headers={"WWW-Authenticate": "Bearer"})
        return Principal(role)


def _token_of(headers, query) -> str | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return query.get("token")


def require(role: Role):
    """A dependency that admits tokens of ``role`` or higher: 401 without, 403 below it."""

    def dependency(request: Request) -> Principal:
        principal = request.app.state.tokens.principal(_token_of(request.headers, request.query_params))
        if principal.role < role:
            raise HTTPException(403, f"this needs the {role.name.lower()} role; the token is {principal.name}")
        return principal

    return dependency


def ws_principal(ws: WebSocket, role: Role) -> Principal:
    principal = ws.app.state.tokens.principal(_token_of(ws.headers, ws.query_params))
    if principal.role < role:
        raise HTTPException(403, f"this needs the {role.name.lower()} role")
    return principal


Viewer = Annotated[Principal, Depends(require(Role.VIEWER))]
Operator = Annotated[Principal, Depends(require(Role.OPERATOR))]
Admin = Annotated[Principal, Depends(require(Role.ADMIN))]


def get_station(request: Request) -> Station:
    return request.app.state.station


StationDep = Annotated[Station, Depends(get_station)]
