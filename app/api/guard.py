"""What keeps one client from slowing the station for the others (and the e-stop for anyone):
bodies capped and tokens checked before a body is read, heavy work in one bounded worker,
and per-token rate limits on the expensive routes."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable
from urllib.parse import parse_qs

from fastapi import Depends, HTTPException, Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.deps import Principal, Role, require, token_of

# Body limits by path prefix (bytes); JSON bodies of the station are small.
UPLOAD_BYTES = 3 * 32 * 2**20 + 2**20  # /measure: an image, a dark frame and a calibration
JSON_BYTES = 64 * 2**10


class BodyTooLarge(Exception):
    pass


class RequestGuard:
    """ASGI middleware for ``/api/``: a request with a body and no valid token is refused
    (401) before its body is read; a body larger than its route's limit is refused (413)
    whether it says its length or streams it."""

    def __init__(self, app: ASGIApp, *, tokens: Callable[[], object]):
        self.app = app
        self.tokens = tokens

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith("/api/") or \
                scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        limit = UPLOAD_BYTES if scope["path"].endswith("/measure") else JSON_BYTES
        length = headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            return await _refuse(send, 413, f"the request body is larger than {limit} bytes")
        if "content-length" in headers or "transfer-encoding" in headers:
            query = {k: v[0] for k, v in parse_qs(scope.get("query_string", b"").decode("latin-1")).items()}
            try:
                self.tokens().principal(token_of(headers, query))
            except HTTPException as exc:
                return await _refuse(send, exc.status_code, exc.detail, {"WWW-Authenticate": "Bearer"})
        received, started = 0, False

        async def counted() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge
            return message

        async def sending(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted, sending)
        except BodyTooLarge:
            if not started:
                await _refuse(send, 413, f"the request body is larger than {limit} bytes")


async def _refuse(send: Send, status: int, detail: str, headers: dict[str, str] | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


class HeavyWork:
    """One worker thread for the CPU-heavy requests (decoding and measuring uploads, GLB
    export, calibration), with ``queue`` more waiting at most: beyond that, 503 at once.
    The event loop and the e-stop never wait for it."""

    def __init__(self, *, workers: int = 1, queue: int = 2):
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="heavy")
        self._slots = threading.BoundedSemaphore(workers + queue)

    async def run(self, fn: Callable, *args):
        if not self._slots.acquire(blocking=False):
            raise HTTPException(503, "the station is busy with other heavy requests; try again",
                                headers={"Retry-After": "1"})
        try:
            return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)
        finally:
            self._slots.release()

    def free(self) -> int:
        """How many more heavy requests would be taken now."""
        return self._slots._value

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


class RateLimit:
    """A token bucket per token: ``rate_hz`` requests a second, ``burst`` at once; 429 beyond."""

    def __init__(self, rate_hz: float, burst: int):
        self.rate_hz, self.burst = rate_hz, burst
        self._buckets: dict[tuple[str, Role], tuple[float, float]] = {}

    async def take(self, who: Principal) -> None:
        """Take one request from ``who``'s bucket, or refuse it (429) after a pause: a client
        in a tight loop then costs the station one refusal a second, not hundreds."""
        now = time.monotonic()
        key = (who.name, who.role)
        level, at = self._buckets.get(key, (float(self.burst), now))
        level = min(float(self.burst), level + (now - at) * self.rate_hz)
        if level < 1.0:
            wait_s = (1.0 - level) / self.rate_hz
            self._buckets[key] = (level, now)
            await asyncio.sleep(min(wait_s, TARPIT_S))  # on the event loop, costing nothing meanwhile
            raise HTTPException(429, f"too many requests from {who.name}: at most {self.rate_hz:g} a second",
                                headers={"Retry-After": f"{wait_s:.1f}"})
        self._buckets[key] = (level - 1.0, now)


# The expensive routes' limits: requests a second and burst, per token. A GLB export is
# an engineer's download (each costs a tenth of a second of the machine), a measurement an
# integrator's script.
RATE_LIMITS = {"measure": (2.0, 4), "scene": (0.5, 2)}
TARPIT_S = 1.0  # the longest a refused request is held before its 429


def rate_limits() -> dict[str, RateLimit]:
    """One app's buckets (``app.state.limits``)."""
    return {name: RateLimit(rate, burst) for name, (rate, burst) in RATE_LIMITS.items()}


def limited(name: str, role: Role = Role.VIEWER):
    """A dependency: the role's token check, then the app's rate limit ``name``."""
    check = require(role)

    async def dependency(request: Request, who: Principal = Depends(check)) -> Principal:
        await request.app.state.limits[name].take(who)
        return who

    return dependency


# Every answer: never shown inside another site's frame, its URL (with a page's token) never
# sent on as a referrer, its type never guessed.
SECURITY_HEADERS = [(b"referrer-policy", b"no-referrer"), (b"x-frame-options", b"SAMEORIGIN"),
                    (b"content-security-policy", b"frame-ancestors 'self'"), (b"x-content-type-options", b"nosniff")]


class SecurityHeaders:
    """Adds ``SECURITY_HEADERS`` to every HTTP answer."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def sending(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *SECURITY_HEADERS]}
            await send(message)

        await self.app(scope, receive, sending)
