"""The server's connections: a flood of half-open ones is closed at the door and makes room
for the next real request, and none waits for its headers longer than the timeout
(app/api/connections.py), on a real uvicorn server on loopback."""

import asyncio
import logging
import socket
import threading

import pytest
import uvicorn

from app.api.connections import BROWSER_CONNECTIONS, Admission, GuardedServer, QuietRepeats
from app.serve import free_port
from tests.app.conftest import wait_until

PARTIAL = b"GET /ok HTTP/1.1\r\nHost: station\r\nX-Slow: "  # headers never finished
FLOOD = "127.0.0.2"  # loopback, not the address the real requests come from


async def app(scope, receive, send):
    if scope["type"] != "http":
        return
    if scope["path"] == "/slow":
        await asyncio.sleep(0.5)  # longer than the header timeout: a request in progress is not cut
    await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"2")]})
    await send({"type": "http.response.body", "body": b"ok"})


@pytest.fixture
def server():
    """A server with the guarded protocol; ``start(max_connections, header_timeout_s)``."""
    running = []

    def start(max_connections, header_timeout_s):
        port = free_port()
        srv = GuardedServer(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="critical", lifespan="off"),
                            max_connections, header_timeout_s)
        thread = threading.Thread(target=srv.run, daemon=True)
        thread.start()
        running.append((srv, thread))
        while not srv.started:
            if not thread.is_alive():
                raise RuntimeError("the server did not start")
            threading.Event().wait(0.01)
        return port, srv.admission

    yield start
    for srv, thread in running:
        srv.should_exit = True
        thread.join(timeout=10)


def half_open(port: int, source: str = "127.0.0.1") -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), source_address=(source, 0))
    s.sendall(PARTIAL)
    return s


def closed_by_server(s: socket.socket, within_s: float = 10.0) -> bool:
    s.settimeout(within_s)
    try:
        return s.recv(1024) == b""
    except ConnectionResetError:
        return True
    except socket.timeout:
        return False


def get(port: int, path: str = "/ok") -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: station\r\nConnection: close\r\n\r\n".encode())
        answer = b""
        while chunk := s.recv(4096):
            answer += chunk
        return answer


def test_a_flood_is_closed_at_the_door_and_makes_room_for_a_real_request(server):
    port, admission = server(max_connections=20, header_timeout_s=60.0)
    flood = [half_open(port, FLOOD) for _ in range(60)]
    # At the cap, the flood's address holding them all: its next 40 closed as accepted.
    assert all(closed_by_server(s) for s in flood[20:])
    # The door counts at once; the 20 it let in reach the event loop when it gets to them.
    assert admission.refused == 40
    wait_until(lambda: len(admission.open) == 20 and not admission.arriving, 10, "the 20 let in, counted open")
    answer = get(port)  # another address's: let in, a flood's connection closed for it
    assert answer.startswith(b"HTTP/1.1 200") and answer.endswith(b"ok")
    assert closed_by_server(flood[0])  # the longest waiting
    for s in flood:
        s.close()


def test_no_connection_waits_for_its_headers_past_the_timeout(server):
    port, admission = server(max_connections=20, header_timeout_s=0.3)
    assert closed_by_server(half_open(port))
    # After an answer, a second request's headers trickled in: closed as well.
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.sendall(b"GET /ok HTTP/1.1\r\nHost: station\r\n\r\n")
    answer = b""
    while not answer.endswith(b"ok"):  # the headers and the body may come apart
        answer += s.recv(4096)
    assert answer.startswith(b"HTTP/1.1 200")
    s.sendall(PARTIAL)
    assert closed_by_server(s)
    # A request in progress longer than the timeout is answered, not cut.
    assert get(port, "/slow").endswith(b"ok")


def test_the_victim_is_the_floods_trickler_before_a_connection_not_yet_read():
    """A flood is accepted in a batch before any of its connections is read: the real
    request's connection, accepted among them, has sent nothing the server has read yet. The
    cap closes a connection of the address holding the most, those trickling their headers
    first, oldest first; one not yet read only when none trickles; never one in a request;
    another address's only when the flood's has none left to close."""
    admission = Admission(max_connections=3)
    fresh, slow1, slow2, busy, new = (object() for _ in range(5))
    for conn in (fresh, slow1, slow2):
        assert admission.admit(conn, "flood") is None
    admission.trickle(slow1)
    admission.trickle(slow2)
    assert admission.admit(busy, "flood") is slow1  # the longest trickling, not the older fresh one
    admission.gone(slow1)
    admission.busy(busy)
    assert admission.admit(new, "flood") is slow2
    admission.gone(slow2)
    admission.trickle(new)
    assert admission.admit(object(), "flood") is new
    admission.gone(new)
    flood = object()
    assert admission.admit(flood, "flood") is fresh  # none trickles: the longest waiting
    admission.gone(fresh)
    # The operator's connection, the oldest of all, waits for its headers: the flood's go first.
    admission = Admission(max_connections=2)
    operator, a, b = object(), object(), object()
    assert admission.admit(operator, "operator") is None and admission.admit(a, "flood") is None
    assert admission.admit(b, "flood") is a
    admission.gone(a)
    assert admission.admit(object(), "flood") is b


def test_the_door_refuses_at_the_cap_only_an_address_holding_its_share_and_more_than_a_browser():
    admission = Admission(max_connections=12)
    for address, n in (("flood", 8), ("operator", 4)):
        for _ in range(n):
            assert admission.knock(address)
            admission.admit(object(), address)
    assert not admission.knock("flood") and admission.refused == 1  # 8 of 12: more than its share of 6
    assert admission.knock("operator")  # 4: what a browser may hold, let in (and a flood's closed for it)
    assert admission.knock("new")
    # Under the cap, everyone is let in; those let in but not yet arrived count.
    admission = Admission(max_connections=12)
    assert all(admission.knock("flood") for _ in range(12))
    assert not admission.knock("flood")
    assert BROWSER_CONNECTIONS < 12


def test_a_repeated_error_is_logged_once_per_period():
    records = []
    log = logging.getLogger("trussalign-test-quiet")
    log.addFilter(QuietRepeats(period_s=3600.0))
    log.addHandler(type("H", (logging.Handler,), {"emit": lambda self, r: records.append(r.getMessage())})())
    log.propagate = False
    for _ in range(1000):
        try:
            raise OSError(24, "Too many open files")
        except OSError:
            log.error("socket.accept() out of system resource", exc_info=True)
    log.error("another error")
    assert records == ["socket.accept() out of system resource", "another error"]
