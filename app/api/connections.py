"""The connections a client can hold: capped, and none kept waiting for its headers.

uvicorn times out a connection idle between requests, but not one that never finishes its
request's headers: a client trickling half a header (slowloris) holds a descriptor and a
slot for as long as it likes, and a thousand of them took the e-stop's request with them.
``GuardedServer`` is uvicorn's server with its listening socket accepted by a thread of its
own (the door) and ``guarded_h11``, uvicorn's HTTP/1.1 protocol, with three rules more:

- at the cap, a new connection from an address holding at least its share of the open ones
  and more than a browser opens (a flood's) is closed by the door as it is accepted: the
  event loop never sees it, and the kernel's queue of connections is drained at once, so a
  real request waits behind no flood (accepted on the event loop, a flood of 1,100 held the
  e-stop's connection 160-590 ms in that queue);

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
import socket
import threading
import time
from collections import Counter

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

MAX_CONNECTIONS = 256  # far below the descriptors a process has, far above a station's clients
HEADER_TIMEOUT_S = 5.0  # a request's headers must be complete this long after the wait began
BROWSER_CONNECTIONS = 6  # what a browser opens to one host at most (HTTP/1.1)

log = logging.getLogger("trussalign.connections")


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
        self.arriving: Counter[str] = Counter()  # let in by the door, not yet on the event loop
        self.refused = 0  # closed by the door
        self._lock = threading.Lock()  # the counts, between the door's thread and the loop's

    def knock(self, address: str) -> bool:
        """From the door's thread: whether a new connection from ``address`` comes in. At the
        cap, not if its address holds at least its share of the open connections and more
        than a browser opens: a flood's, closed before it costs the event loop anything."""
        with self._lock:
            held = self.per_address[address] + self.arriving[address]
            total = len(self.open) + sum(self.arriving.values())
            share = total / max(1, len(self.per_address))
            if total >= self.max_connections and held > BROWSER_CONNECTIONS and held >= share:
                self.refused += 1
                return False
            self.arriving[address] += 1
            return True

    def failed(self, address: str) -> None:
        """A connection the door let in failed before the event loop counted it in (a TLS
        handshake that failed, a client gone)."""
        with self._lock:
            self._arrived(address)

    def _arrived(self, address: str) -> None:
        if self.arriving[address] > 0:
            self.arriving[address] -= 1
        if self.arriving[address] <= 0:
            del self.arriving[address]

    def admit(self, conn: asyncio.Protocol, address: str = "") -> asyncio.Protocol | None:
        """Count ``conn`` (from ``address``) in; returns the connection to close for it, or
        None. The victim comes from the address holding the most connections (a flood's, not
        the operator's), and is its connection trickling longest, else waiting longest:
        never one in a request, and one not yet read (a flood is accepted in a batch before
        any of it is read) only when none trickles. When all are in requests and twice the
        cap are open, ``conn`` itself."""
        with self._lock:
            self._arrived(address)  # from the door's count to the open ones, at once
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
        with self._lock:
            address = self.open.pop(conn, None)
            if address is not None:
                self.per_address[address] -= 1
                if not self.per_address[address]:
                    del self.per_address[address]
        self.busy(conn)


def guarded_h11(max_connections: int = MAX_CONNECTIONS, header_timeout_s: float = HEADER_TIMEOUT_S) -> type:
    """uvicorn's HTTP/1.1 protocol with the cap and the header timeout (``GuardedServer``'s);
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


class GuardedServer(uvicorn.Server):
    """uvicorn's server with the guarded protocol, its listening socket accepted by the door:
    a thread of its own that closes a flood's connections as it accepts them (``Admission.knock``)
    and hands the others to the event loop. ``admission`` counts its connections."""

    def __init__(self, config: uvicorn.Config, max_connections: int = MAX_CONNECTIONS,
                 header_timeout_s: float = HEADER_TIMEOUT_S):
        config.http = guarded_h11(max_connections, header_timeout_s)
        self.admission: Admission = config.http.admission
        self._listener: socket.socket | None = None
        self._arrivals: set[asyncio.Task] = set()
        super().__init__(config)

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        self._listener = self.config.bind_socket()  # exits as uvicorn does if the port is taken
        self._listener.listen(self.config.backlog)
        self._listener.settimeout(0.25)  # how soon the door sees that it is closed
        await super().startup(sockets=[])  # the lifespan, and no listener of uvicorn's own
        loop = asyncio.get_running_loop()
        threading.Thread(target=self._door, args=(self._listener, loop), name="door", daemon=True).start()

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        if self._listener is not None:
            self._listener.close()  # the door's next wait ends it
        await super().shutdown(sockets)

    def _door(self, listener: socket.socket, loop: asyncio.AbstractEventLoop) -> None:
        while listener.fileno() != -1:
            try:
                conn, peer = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                if listener.fileno() == -1:
                    return
                log.error("accepting a connection failed", exc_info=True)  # said once a period
                time.sleep(0.01)  # e.g. out of descriptors: the queue waits meanwhile
                continue
            address = peer[0] if isinstance(peer, tuple) else ""
            if not self.admission.knock(address):
                conn.close()
                continue
            try:
                loop.call_soon_threadsafe(self._arrive, conn, address)
            except RuntimeError:  # the loop closed meanwhile
                conn.close()
                return

    def _arrive(self, conn: socket.socket, address: str) -> None:
        task = asyncio.get_running_loop().create_task(self._connect(conn, address))
        self._arrivals.add(task)
        task.add_done_callback(self._arrivals.discard)

    async def _connect(self, conn: socket.socket, address: str) -> None:
        config, loop = self.config, asyncio.get_running_loop()
        try:
            await loop.connect_accepted_socket(
                lambda: config.http_protocol_class(config=config, server_state=self.server_state,
                                                   app_state=self.lifespan.state, _loop=loop),
                conn, ssl=config.ssl)
        except Exception:  # a TLS handshake that failed, a client gone: its connection only
            log.debug("a connection failed as it came in", exc_info=True)
            conn.close()
            self.admission.failed(address)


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
