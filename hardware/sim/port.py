"""The simulated controller's ends of the line: a pseudo-terminal (the host opens its path
with pyserial, exactly as it opens ``/dev/ttyUSB0``) and, optionally, a TCP port for
``socket://``; one thread serves both and hands what arrives to the controller."""

from __future__ import annotations

import os
import select
import socket
import threading
import tty
from typing import Callable


class SimPort:
    """A pty and a TCP listener, served by one thread.

    Args:
        on_bytes: Called with each chunk received, from the port's thread.
        on_idle: Called after each pass (about every 5 ms): the controller's motion and
            its replies due.
        reading: Whether to read now; while False nothing is read (the bytes wait in the
            line's buffer, and the writer blocks once it is full).
    """

    def __init__(self, on_bytes: Callable[[bytes], None], on_idle: Callable[[], None], *,
                 reading: Callable[[], bool] = lambda: True):
        self._on_bytes, self._on_idle, self._reading = on_bytes, on_idle, reading
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.pty_path: str | None = None
        self._server: socket.socket | None = None
        self._client: socket.socket | None = None

    def start_pty(self) -> str:
        """Open a pseudo-terminal pair (a new one in place of the last: a USB device that
        re-enumerated) and return the path the host should open."""
        old = (self._master, self._slave)
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        self._master, self._slave = master, slave
        self.pty_path = os.ttyname(slave)
        for fd in old:
            if fd is not None:
                os.close(fd)
        self._ensure_thread()
        return self.pty_path

    def start_tcp(self, port: int = 0, host: str = "127.0.0.1") -> int:
        """Listen on a TCP port (``socket://host:port``); returns the port."""
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((host, port))
        srv.listen(1)
        srv.setblocking(False)
        self._server = srv
        self._ensure_thread()
        return srv.getsockname()[1]

    @property
    def has_pty(self) -> bool:
        return self._master is not None

    @property
    def has_client(self) -> bool:
        return self._client is not None

    def write(self, data: bytes) -> None:
        if self._master is not None:
            try:
                os.write(self._master, data)
            except OSError:
                pass
        if self._client is not None:
            try:
                self._client.sendall(data)
            except OSError:
                self.drop_client()

    def drop_client(self) -> None:
        """Close the TCP connection (a cable pulled)."""
        if self._client is not None:
            self._client.close()
            self._client = None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        for s in (self._client, self._server):
            if s is not None:
                s.close()

    def _ensure_thread(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sim-controller", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            lines = (self._master, self._client) if self._reading() else ()
            fds = [fd for fd in (*lines, self._server) if fd is not None]
            try:
                readable, _, _ = select.select(fds, [], [], 0.005)
            except (OSError, ValueError, TypeError):  # a pty or a client replaced meanwhile
                continue
            for fd in readable:
                if fd is self._server:
                    self._accept()
                elif fd is self._client:
                    try:
                        data = self._client.recv(4096)
                    except OSError:
                        data = b""
                    if not data:
                        self.drop_client()
                    else:
                        self._on_bytes(data)
                else:
                    try:
                        self._on_bytes(os.read(fd, 4096))
                    except OSError:
                        pass
            self._on_idle()

    def _accept(self) -> None:
        conn, _ = self._server.accept()
        if self._client is not None:
            self._client.close()
        conn.setblocking(True)
        self._client = conn
