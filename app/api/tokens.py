"""The station's bearer tokens and their roles, viewer < operator < admin: read from the
environment and the config's ``[auth]`` (``Tokens.from_env``), checked in constant time.
Apart from the web edge's dependencies (``app.api.deps``), so that ``trussalign serve``
refuses a bad token before it loads the station."""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from enum import IntEnum

from fastapi import HTTPException

from app.config import MIN_TOKEN_CHARS, AuthConfig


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
