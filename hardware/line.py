"""The wire to a controller: any pyserial URL, kept open, read line by line.

``SerialLine(url)`` opens ``/dev/tty*``, ``socket://host:port`` or ``loop://`` alike
(``serial.serial_for_url``) without resetting the board, reads in a thread of its own and
hands each line on; a port that fails (a USB device unplugged, a socket closed by the
controller) is reopened with a backoff, and each reopening is told. Writes are one at a
time and bounded: a controller that stops reading fails a write after ``write_timeout_s``
instead of holding anything up.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Callable

import serial

try:
    from termios import error as TermiosError  # a tty's drain on a closed descriptor (not an OSError)
except ImportError:  # not POSIX: no termios
    TermiosError = OSError

BACKOFF_S = (0.1, 2.0)  # the first and the longest wait between attempts to reopen
# A port closed under a read or a write fails with these, besides pyserial's own
# (its select on a closed descriptor: ValueError, TypeError, AttributeError; its flush on
# one: termios' error).
PORT_FAILURES = (OSError, TermiosError, serial.SerialException, TypeError, ValueError, AttributeError)


class LinkError(RuntimeError):
    """The controller did not answer within the retries, or the port failed."""


class SerialLine:
    """One controller's port.

    Args:
        url: Any pyserial URL.
        on_line: Called from the reader with each line received (without its newline).
        on_open: Called after the port (re)opened, before anything is read from it.
        on_error: Called with what went wrong on the port (a disconnection, a failed reopening).
        reconnect_s: Longest a write waits for the port to come back.
        write_timeout_s: A write that blocks this long fails.
    """

    def __init__(self, url: str, *, on_line: Callable[[bytes], None], on_open: Callable[[], None],
                 on_error: Callable[[str], None], baudrate: int = 115200, reconnect_s: float = 5.0,
                 write_timeout_s: float = 0.5):
        self.url = url
        self.baudrate = baudrate
        self.reconnect_s = reconnect_s
        self.write_timeout_s = write_timeout_s
        self.reconnects = 0
        self.last_heard = time.monotonic()  # the last byte from the controller
        self._on_line, self._on_open, self._on_error = on_line, on_open, on_error
        self._port: serial.SerialBase | None = None
        self._connected = threading.Event()
        self._closing = threading.Event()
        self._write_lock = threading.Lock()  # one line or byte at a time on the wire, held only to write
        self._reader: threading.Thread | None = None

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        """Whether the port is open, or opens within ``timeout_s``."""
        return self._connected.wait(timeout_s)

    def open(self) -> None:
        """Open the port and start reading it."""
        self._open()
        self._reader = threading.Thread(target=self._read_loop, name="controller-line", daemon=True)
        self._reader.start()

    def write(self, data: bytes) -> None:
        """Write and flush ``data``, waiting up to ``reconnect_s`` for the port to be open.

        Raises:
            LinkError: the port is not open, or the write failed (timed out).
        """
        if not self._connected.wait(self.reconnect_s):
            raise LinkError(f"{self.url}: not connected")
        try:
            with self._write_lock:
                self._port.write(data)
                self._port.flush()
        except PORT_FAILURES as exc:
            self._connected.clear()
            raise LinkError(f"{self.url}: write failed: {exc}") from exc

    def write_now(self, data: bytes) -> None:
        """Write ``data`` if the port is open, without waiting for it (the e-stop byte, the
        heartbeat).

        Raises:
            LinkError: the port is not open, or the write failed.
        """
        port = self._port
        if port is None or not self._connected.is_set():
            raise LinkError(f"{self.url}: not connected")
        try:
            with self._write_lock:
                port.write(data)
                port.flush()
        except PORT_FAILURES as exc:
            raise LinkError(f"{self.url}: write failed: {exc!r}") from exc

    def close(self) -> None:
        self._closing.set()
        self._connected.clear()
        self._close_port()
        if self._reader is not None:
            self._reader.join(timeout=2)

    def _open(self) -> None:
        port = serial.serial_for_url(self.url, do_not_open=True, baudrate=self.baudrate, timeout=0.05,
                                     write_timeout=self.write_timeout_s)
        # No reset on open: boards that reset on DTR (Arduino style) keep running.
        port.dtr = False
        port.rts = False
        port.open()
        self._port = port
        self._on_open()
        self._connected.set()

    def _close_port(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except (OSError, serial.SerialException):
                pass

    def _read_loop(self) -> None:
        buf = b""
        backoff = BACKOFF_S[0]
        while not self._closing.is_set():
            if not self._connected.is_set():
                try:
                    self._open()
                except (OSError, serial.SerialException) as exc:
                    self._on_error(f"reconnecting: {exc}")
                    time.sleep(backoff)
                    backoff = min(2 * backoff, BACKOFF_S[1])
                    continue
                self.reconnects += 1
                backoff, buf = BACKOFF_S[0], b""
            try:
                data = self._port.read(max(1, self._port.in_waiting))
                if not data and self.url.startswith("socket://") and not self._socket_alive():
                    raise serial.SerialException("connection closed by the controller")
            except PORT_FAILURES as exc:
                if self._closing.is_set():
                    return
                self._on_error(f"disconnected: {exc}")
                self._connected.clear()
                self._close_port()
                continue
            if data:
                self.last_heard = time.monotonic()
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                self._on_line(line)

    def _socket_alive(self) -> bool:
        """pyserial's socket:// read returns b'' both on timeout and on a closed peer."""
        sock = getattr(self._port, "_socket", None)
        if sock is None:
            return False
        try:
            sock.setblocking(False)
            try:
                peek = sock.recv(1, socket.MSG_PEEK)
            finally:
                sock.setblocking(True)
                sock.settimeout(0.05)
            return peek != b""
        except BlockingIOError:
            return True
        except OSError:
            return False
