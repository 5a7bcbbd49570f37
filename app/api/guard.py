"""What keeps one client from slowing the station for the others (and the e-stop for anyone):
bodies capped and tokens checked before a body is read, heavy work in one bounded worker
(a process of its own for the CPU-bound work: it never holds the station's interpreter),
and per-token rate limits on the expensive routes."""

from __future__ import annotations

import asyncio
import json
import multiprocessing
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Callable
from urllib.parse import parse_qs, urlsplit

from fastapi import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.deps import token_of
from app.api.tokens import Principal, Role

# Body limits by path prefix (bytes); JSON bodies of the station are small.
UPLOAD_BYTES = 3 * 32 * 2**20 + 2**20  # /measure: an image, a dark frame and a calibration
JSON_BYTES = 64 * 2**10


# A body that sends nothing for BODY_IDLE_S, or is not whole BODY_DEADLINE_S after it began,
# is cut (408): an upload held open must not hold its worker, its slot or its memory.
BODY_IDLE_S = 10.0
BODY_DEADLINE_S = 120.0  # the largest upload (97 MB) at 10 Mbit/s takes 80 s


class BodyTooLarge(Exception):
    pass


class BodyLate(Exception):
    pass


class RequestGuard:
    """ASGI middleware for ``/api/``: a request with a body and no valid token is refused
    (401) before its body is read; a body larger than its route's limit is refused (413)
    whether it says its length or streams it; one that stalls or trickles past
    ``body_idle_s`` / ``body_deadline_s`` is cut (408)."""

    def __init__(self, app: ASGIApp, *, tokens: Callable[[], object], body_idle_s: float = BODY_IDLE_S,
                 body_deadline_s: float = BODY_DEADLINE_S):
        self.app = app
        self.tokens = tokens
        self.body_idle_s, self.body_deadline_s = body_idle_s, body_deadline_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith("/api/") or \
                scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            return await self.app(scope, receive, send)
        headers = _headers(scope)
        limit = UPLOAD_BYTES if scope["path"].endswith("/measure") else JSON_BYTES
        length = headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            return await _refuse(send, 413, f"the request body is larger than {limit} bytes")
        if "content-length" in headers or "transfer-encoding" in headers:
            try:
                _principal(scope, self.tokens())
            except HTTPException as exc:
                return await _refuse(send, exc.status_code, exc.detail, {"WWW-Authenticate": "Bearer"})
        received, started, whole = 0, False, False
        deadline = time.monotonic() + self.body_deadline_s

        async def counted() -> Message:
            nonlocal received, whole
            if whole:  # after the body (a stream's wait for the client to go): no timeout
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), max(0.0, min(self.body_idle_s,
                                                                         deadline - time.monotonic())))
            except asyncio.TimeoutError:
                raise BodyLate from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge
            whole = message["type"] != "http.request" or not message.get("more_body", False)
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
        except BodyLate:
            if not started:
                await _refuse(send, 408, f"the request body did not come in time (nothing for {self.body_idle_s:g} s, "
                                         f"or not whole after {self.body_deadline_s:g} s)")


def _headers(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}


def _principal(scope: Scope, tokens) -> Principal:
    """Who sends this request, from its token (header or ``?token=``), before any route.

    Raises:
        HTTPException: no token, or not a valid one (401).
    """
    query = {k: v[0] for k, v in parse_qs(scope.get("query_string", b"").decode("latin-1")).items()}
    return tokens.principal(token_of(_headers(scope), query))


async def _refuse(send: Send, status: int, detail: str, headers: dict[str, str] | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


class HeavyWork:
    """One worker for the heavy requests, with ``queue`` more waiting at most: beyond that,
    503 at once. The event loop and the e-stop never wait for it.

    CPU-bound work (parsing and measuring uploads, calibrating, checking with a bar) runs in
    a worker process (``process=True``: a module-level function, its arguments and result
    pickled), started at the first such request: in the station's process it would hold the
    interpreter's lock from the frame thread and the e-stop's answer; a worker that dies
    (killed, out of memory) is replaced and its request answered 503. Work that needs the
    station's live state (the GLB of its scene) runs in a thread."""

    def __init__(self, *, workers: int = 1, queue: int = 2):
        self._threads = ThreadPoolExecutor(workers, thread_name_prefix="heavy")
        self._processes: ProcessPoolExecutor | None = None
        self._slots = threading.BoundedSemaphore(workers + queue)

    def _process_pool(self) -> ProcessPoolExecutor:
        if self._processes is None:
            # Spawned, never forked: a fork of this many-threaded process could inherit a lock held.
            self._processes = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        return self._processes

    async def run(self, fn: Callable, *args, process: bool = False):
        if not self._slots.acquire(blocking=False):
            raise HTTPException(503, "the station is busy with other heavy requests; try again",
                                headers={"Retry-After": "1"})
        try:
            pool = self._process_pool() if process else self._threads
            try:
                return await asyncio.get_running_loop().run_in_executor(pool, fn, *args)
            except BrokenProcessPool:
                if self._processes is pool:
                    self._processes = None
                raise HTTPException(503, "the worker for heavy requests ended (out of memory?); try again",
                                    headers={"Retry-After": "1"}) from None
        finally:
            self._slots.release()

    def free(self) -> int:
        """How many more heavy requests would be taken now."""
        return self._slots._value

    def close(self) -> None:
        self._threads.shutdown(wait=False, cancel_futures=True)
        if self._processes is not None:
            workers = list((getattr(self._processes, "_processes", None) or {}).values())  # not public: its processes
            self._processes.shutdown(wait=False, cancel_futures=True)
            for worker in workers:  # a calibration half done is not waited for at a stop
                worker.terminate()


class RateLimit:
    """A token bucket per token: ``rate_hz`` requests a second, ``burst`` at once; 429 beyond,
    after holding the refused request up to ``tarpit_s``."""

    def __init__(self, rate_hz: float, burst: int, tarpit_s: float | None = None):
        self.rate_hz, self.burst = rate_hz, burst
        self.tarpit_s = TARPIT_S if tarpit_s is None else tarpit_s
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
            await asyncio.sleep(min(wait_s, self.tarpit_s))  # on the event loop, costing nothing meanwhile
            raise HTTPException(429, f"too many requests from {who.name}: at most {self.rate_hz:g} a second",
                                headers={"Retry-After": f"{wait_s:.1f}"})
        self._buckets[key] = (level - 1.0, now)


# Limits per token: requests a second and burst. Every route of the API counts against
# "api" (a script's loop, not a flood); some against a bucket of their own as well: the
# downloads made anew at each request (a PNG of the frame, the history and its CSV over
# the audit log), a GLB export (an engineer's download: each costs a tenth of a second of
# the machine), a measurement (an integrator's script). The e-stop and the status are never
# limited. All are taken before a request's body is read.
RATE_LIMITS = {"api": (50.0, 100), "downloads": (2.0, 6), "measure": (2.0, 4), "scene": (0.5, 2)}
BUCKETS = {"/api/v1/frame.png": "downloads", "/api/v1/history": "downloads", "/api/v1/history.csv": "downloads",
           "/api/v1/measure": "measure", "/api/v1/scene.glb": "scene"}
UNLIMITED = ("/api/v1/estop", "/api/v1/status")
# The heavy work's routes: one at a time per token (the worker is shared by all).
HEAVY = ("/api/v1/measure", "/api/v1/scene.glb", "/api/v1/calibration/compute", "/api/v1/calibration/check")
TARPIT_S = 1.0  # the longest a refused request is held before its 429


def rate_limits() -> dict[str, RateLimit]:
    """One app's buckets (``app.state.limits``)."""
    return {name: RateLimit(rate, burst) for name, (rate, burst) in RATE_LIMITS.items()}


class RateGuard:
    """ASGI middleware for ``/api/``: each request of a valid token takes one from its
    "api" bucket and from its route's own (``BUCKETS``), and a heavy one (``HEAVY``) waits
    for none of the same token's: beyond, 429, before the route runs or its body is read.
    The e-stop and the status pass first, never counted. A request without a valid token is
    the route's to refuse (401)."""

    def __init__(self, app: ASGIApp, *, tokens: Callable[[], object], limits: Callable[[], dict[str, RateLimit]]):
        self.app = app
        self.tokens = tokens
        self.limits = limits
        self._heavy: set[tuple[str, Role]] = set()  # tokens with a heavy request in progress (event loop only)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or not path.startswith("/api/") or path in UNLIMITED:
            return await self.app(scope, receive, send)
        try:
            who = _principal(scope, self.tokens())
        except HTTPException:
            return await self.app(scope, receive, send)
        limits = self.limits()
        key = (who.name, who.role)
        try:
            await limits["api"].take(who)
            if path in BUCKETS:
                await limits[BUCKETS[path]].take(who)
            if path in HEAVY and key in self._heavy:
                raise HTTPException(429, f"{who.name} has a heavy request in progress: one at a time",
                                    headers={"Retry-After": "1"})
        except HTTPException as exc:
            return await _refuse(send, exc.status_code, exc.detail, exc.headers)
        if path not in HEAVY:
            return await self.app(scope, receive, send)
        self._heavy.add(key)
        try:
            await self.app(scope, receive, send)
        finally:
            self._heavy.discard(key)


LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")


class HostCheck:
    """ASGI middleware: a request (or WebSocket) whose ``Host`` is not one of ``allowed``
    is refused (400) before anything else. A web page that had its own name pointed at this
    machine (DNS rebinding) sends its own name as the Host, and is refused so."""

    def __init__(self, app: ASGIApp, *, allowed: frozenset[str]):
        self.app = app
        self.allowed = frozenset(h.lower() for h in allowed)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        host = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"host"), "")
        try:
            name = (urlsplit(f"//{host}").hostname or "").lower()
        except ValueError:
            name = ""
        if name in self.allowed:
            return await self.app(scope, receive, send)
        if scope["type"] == "websocket":
            return await send({"type": "websocket.close", "code": 4400})
        await _refuse(send, 400, f"host {host!r} is not this station's (serve --allowed-host names more)")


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
