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
from fastapi.security import APIKeyQuery, HTTPBearer

from app.api.hub import FrameHub
from app.config import MIN_TOKEN_CHARS, AuthConfig
from app.station import Station


class Role(IntEnum):
    VIEWER = 1
    OPERATOR = 2
    ADMIN = 3


@dataclass(frozen=True)
class Principal:
    role: Role
    name: str  # who the audit log names: the token's name, or its role for the role tokens


class TokenError(ValueError):
    """A configured token that cannot be used (too short, not printable ASCII); says which."""


@dataclass
class Tokens:
    """The accepted bearer tokens, by their bytes, with who holds each."""

    by_token: dict[bytes, Principal]
    generated_operator: str | None = None

    @property
    def has_admin(self) -> bool:
        """Whether any token is an admin's (the calibration page needs one)."""
        return any(p.role == Role.ADMIN for p in self.by_token.values())

    @classmethod
    def of(cls, tokens: dict[str, Role]) -> "Tokens":
        """Tokens named after their roles (tests, and the role tokens of the config)."""
        return cls({t.encode(): Principal(r, r.name.lower()) for t, r in tokens.items()})

    @classmethod
    def from_env(cls, auth: AuthConfig) -> "Tokens":
        """The tokens of ``[auth]`` and the environment; an operator token generated if none.

        Raises:
            TokenError: a token shorter than MIN_TOKEN_CHARS or not printable ASCII.
        """
        found: dict[bytes, Principal] = {}
        generated = None

        def add(token: str, principal: Principal, where: str) -> None:
            if len(token) < MIN_TOKEN_CHARS or not all(33 <= ord(c) <= 126 for c in token):
                raise TokenError(f"{where}: a token needs {MIN_TOKEN_CHARS} or more printable ASCII characters "
                                 "(e.g. python3 -c 'import secrets; print(secrets.token_urlsafe(18))')")
            key = token.encode()
            if key in found and found[key] != principal:
                raise TokenError(f"{where}: the same token is given twice")
            found[key] = principal

        for role in Role:
            env = f"TRUSSALIGN_{role.name}_TOKEN"
            token = os.environ.get(env) or getattr(auth, f"{role.name.lower()}_token")
            if token:
                add(token, Principal(role, role.name.lower()), env if os.environ.get(env) else
                    f"auth.{role.name.lower()}_token")
        for k, t in enumerate(auth.tokens):
            add(t.token, Principal(Role[t.role.upper()], t.name), f"auth.tokens.{k}")
        if not any(p.role == Role.OPERATOR for p in found.values()):
            generated = secrets.token_urlsafe(18)
            found[generated.encode()] = Principal(Role.OPERATOR, "operator")
        return cls(found, generated)

    def principal(self, token: str | None) -> Principal:
        """Who holds ``token``: compared in constant time as bytes, whatever its characters.

        Raises:
            HTTPException: 401 without a token, or for an unknown one.
        """
        if not token:
            raise HTTPException(401, "a bearer token is required (Authorization: Bearer <token>)",
                                headers={"WWW-Authenticate": "Bearer"})
        given = token.encode("utf-8", "surrogateescape")
        found = None
        for key, principal in self.by_token.items():  # every key compared: the time says nothing
            if secrets.compare_digest(key, given):
                found = principal
        if found is None:
            raise HTTPException(401, "unknown token", headers={"WWW-Authenticate": "Bearer"})
        return found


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
