"""The connections a client can hold: capped, and none kept waiting for its headers.

uvicorn times out a connection idle between requests, but not one that never finishes its
request's headers: a client trickling half a header (slowloris) holds a descriptor and a
slot for as long as it likes, and a thousand of them took the e-stop's request with them.
``guarded_h11`` is uvicorn's HTTP/1.1 protocol with two rules more:

- a connection waiting for a request's headers (just opened, or idle after an answer) is
  closed ``header_timeout_s`` after it began to wait, however it trickles;
- at most ``max_connections`` are open: a new one beyond that closes one of the client
  address holding the most (a flood's, not the operator's), the one trickling its headers
  longest, else the one waiting longest (never one in the middle of a request), so that a
  flood of half-open connections makes room for the next real request instead of refusing
  it. Only when twice that many are all in requests is a new one closed at once.

A WebSocket leaves the count once upgraded (the stream authenticates it at once and ends
one without a token). A station exposed beyond the machine belongs behind a reverse proxy
all the same (docs/api.md); these rules make ``serve`` safe without one.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter

from uvicorn.protocols.http.h11_impl import H11Protocol

MAX_CONNECTIONS = 256  # far below the descriptors a process has, far above a station's clients
HEADER_TIMEOUT_S = 5.0  # a request's headers must be complete this long after the wait began


class Admission:
    """One server's open connections, by client address, and those waiting for a request's
    headers: the ones that sent part of them (trickling) and the others (new, or idle after
    an answer), each oldest first."""

    def __init__(self, max_connections: int):
        self.max_connections = max_connections
        self.open: dict[asyncio.Protocol, str] = {}  # each connection's client address
        self.per_address: Counter[str] = Counter()
        self.waiting: dict[asyncio.Protocol, None] = {}  # insertion-ordered: the oldest first
        self.trickling: dict[asyncio.Protocol, None] = {}

    def admit(self, conn: asyncio.Protocol, address: str = "") -> asyncio.Protocol | None:
        """Count ``conn`` (from ``address``) in; returns the connection to close for it, or
        None. The victim comes from the address holding the most connections (a flood's, not
        the operator's), and is its connection trickling longest, else waiting longest:
        never one in a request, and one not yet read (a flood is accepted in a batch before
        any of it is read) only when none trickles. When all are in requests and twice the
        cap are open, ``conn`` itself."""
        self.open[conn] = address
        self.per_address[address] += 1
        self.waiting[conn] = None
        if len(self.open) <= self.max_connections:
            return None
        busiest = max(self.per_address, key=self.per_address.__getitem__)
        for mine in (True, False):
            for queue in (self.trickling, self.waiting):
                victim = next((c for c in queue if c is not conn and (not mine or self.open[c] == busiest)), None)
                if victim is not None:
                    return victim
        return conn if len(self.open) > 2 * self.max_connections else None

    def wait(self, conn: asyncio.Protocol) -> None:
        self.trickling.pop(conn, None)
        self.waiting.pop(conn, None)
        self.waiting[conn] = None  # to the end: its wait begins now

    def trickle(self, conn: asyncio.Protocol) -> None:
        """Part of a request's headers came, not all."""
        if self.waiting.pop(conn, 0) is None:
            self.trickling[conn] = None

    def busy(self, conn: asyncio.Protocol) -> None:
        self.waiting.pop(conn, None)
        self.trickling.pop(conn, None)

    def gone(self, conn: asyncio.Protocol) -> None:
        address = self.open.pop(conn, None)
        if address is not None:
            self.per_address[address] -= 1
            if not self.per_address[address]:
                del self.per_address[address]
        self.busy(conn)


def guarded_h11(max_connections: int = MAX_CONNECTIONS, header_timeout_s: float = HEADER_TIMEOUT_S) -> type:
    """uvicorn's HTTP/1.1 protocol with the cap and the header timeout (``uvicorn.run(http=...)``);
    each class made counts its own server's connections."""
    admission = Admission(max_connections)

    class GuardedH11(H11Protocol):
        _timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._waiting()
            victim = admission.admit(self, self.client[0] if self.client else "")
            if victim is not None:
                victim._close()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if not self._in_request():
                admission.trickle(self)  # part of a request's headers, not all

        def on_response_complete(self) -> None:
            self._waiting()
            super().on_response_complete()  # a pipelined request may start a cycle here
            self._in_request()

        def handle_websocket_upgrade(self, event) -> None:
            self._gone()
            super().handle_websocket_upgrade(event)

        def connection_lost(self, exc: Exception | None) -> None:
            self._gone()
            super().connection_lost(exc)

        def _waiting(self) -> None:
            """A request's headers are awaited from now on."""
            admission.wait(self)
            self._cancel()
            self._timer = self.loop.call_later(header_timeout_s, self._close)

        def _in_request(self) -> bool:
            """Whether a request is in progress (its headers complete): it waits no more."""
            if self.cycle is None or self.cycle.response_complete:
                return False
            if self in admission.waiting or self in admission.trickling:
                admission.busy(self)
                self._cancel()
            return True

        def _close(self) -> None:
            self._gone()
            if not self.transport.is_closing():
                self.transport.close()

        def _gone(self) -> None:
            admission.gone(self)
            self._cancel()

        def _cancel(self) -> None:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

    GuardedH11.admission = admission
    return GuardedH11


class QuietRepeats(logging.Filter):
    """A log that says each kind of error once per ``period_s`` (with how many were left out
    since), not once per failed accept: a descriptor shortage must not fill the disk."""

    def __init__(self, period_s: float = 10.0):
        super().__init__()
        self.period_s = period_s
        self._last: dict[tuple[str, str], tuple[float, int]] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        kind = type(record.exc_info[1]).__name__ if record.exc_info and record.exc_info[1] else ""
        key = (record.name, f"{record.msg}|{kind}")
        now = time.monotonic()
        at, left_out = self._last.get(key, (-math.inf, 0))
        if now - at < self.period_s:
            self._last[key] = (at, left_out + 1)
            return False
        if left_out:
            record.msg = f"{record.msg} (and {left_out} more like it in the last {now - at:.0f} s)"
        self._last[key] = (now, 0)
        return True
