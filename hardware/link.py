"""The host side of the controller protocol: exactly-once moves over any pyserial URL.

``ControllerLink(url)`` opens ``/dev/tty*``, ``socket://host:port`` or ``loop://`` alike
(``serial.serial_for_url``). Every outcome becomes a clear state: a move is queued,
sent, accepted, done, refused, cancelled or unknown, with the reason.
"""

from __future__ import annotations

import itertools
import threading
import time
import uuid
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import serial

from hardware.protocol import (ERR_HALTED, ESTOP_BYTE, PROTOCOL_VERSION, Command, FrameError, Reply, parse_pose,
                               parse_reply, unframe)


class MoveState(str, Enum):
    QUEUED = "queued"  # created on the host, not yet sent
    SENT = "sent"  # written, no answer yet
    ACCEPTED = "accepted"  # the controller said ok: it will execute it once
    DONE = "done"
    REFUSED = "refused"  # the controller said err: nothing of it was executed
    CANCELLED = "cancelled"  # halted by STOP or the e-stop (possibly part-way)
    UNKNOWN = "unknown"  # the host could not learn the outcome; see reason

    @property
    def final(self) -> bool:
        return self in (MoveState.DONE, MoveState.REFUSED, MoveState.CANCELLED, MoveState.UNKNOWN)


@dataclass
class Move:
    """One arm move and what became of it."""

    arm: str
    rotvec_deg: tuple[float, float, float]
    translation_mm: tuple[float, float, float]
    id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    seq: int | None = None
    state: MoveState = MoveState.QUEUED
    reason: str = ""
    expected_s: float = 0.0
    changed: threading.Event = field(default_factory=threading.Event, repr=False)

    def _set(self, state: MoveState, reason: str = "") -> None:
        if self.state.final and state != MoveState.UNKNOWN:
            # A late, definite answer may resolve an unknown outcome, nothing else changes.
            if self.state != MoveState.UNKNOWN:
                return
        self.state, self.reason = state, reason
        self.changed.set()


class LinkError(RuntimeError):
    """The controller did not answer within the retries."""


class ControllerLink:
    """A connection to the arms' controller.

    Args:
        url: Any pyserial URL.
        reply_timeout_s: Wait for an ``ok``/``err``/``rs`` before asking ``QUERY``.
        retries: Resends after ``rs`` or an ``unknown`` query, and unanswered queries,
            before giving up on a command.
        speed_mm_s, speed_deg_s: The arms' speeds, to expect when a ``done`` is due.
        done_margin, done_slack_s: A ``done`` is overdue after ``expected * margin + slack``.
        reconnect_s: Longest wait for the port to come back before a command fails.
    """

    def __init__(self, url: str, *, reply_timeout_s: float = 0.5, retries: int = 3,
                 speed_mm_s: float = 20.0, speed_deg_s: float = 5.0, done_margin: float = 3.0,
                 done_slack_s: float = 2.0, reconnect_s: float = 5.0, baudrate: int = 115200):
        self.url = url
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.speed_mm_s = speed_mm_s
        self.speed_deg_s = speed_deg_s
        self.done_margin = done_margin
        self.done_slack_s = done_slack_s
        self.reconnect_s = reconnect_s
        self.baudrate = baudrate
        self.alarm: str | None = None
        self.info: dict[str, str] = {}
        self.reconnects = 0
        self.corrupt_lines = 0
        self.last_error = ""
        self._port: serial.SerialBase | None = None
        self._connected = threading.Event()
        self._closing = threading.Event()
        self._cmd_lock = threading.Lock()
        self._write_lock = threading.Lock()  # one line or byte at a time on the wire, held only to write
        self.estop_confirmed: bool | None = None  # None: no e-stop sent yet
        self._estop_generation = 0
        self._estop_changed = threading.Condition()
        self._estop_watch: threading.Thread | None = None
        self._reply_cond = threading.Condition()
        self._pending: int | None = None
        self._reply: Reply | None = None
        self._moves: dict[int, Move] = {}
        self._seq = itertools.count(1)
        self._needs_hello = True
        self.protocol = 1  # the framing in use: 2 (CRC-16) once the controller's HELLO says so
        self._reader: threading.Thread | None = None

    # ----- connection ---------------------------------------------------------------
    def connect(self) -> dict[str, str]:
        """Open the port, start reading, and shake hands. Returns the controller's HELLO fields."""
        self._open()
        self._reader = threading.Thread(target=self._read_loop, name="controller-link", daemon=True)
        self._reader.start()
        with self._cmd_lock:
            self._hello()
        return self.info

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    @property
    def arms(self) -> list[str]:
        """The arms the controller said it drives (``HELLO``'s ``arms``)."""
        return [a for a in self.info.get("arms", "").split(",") if a]

    @property
    def projectors(self) -> list[str]:
        """The projectors the controller said it switches (``HELLO``'s ``projectors``)."""
        return [p for p in self.info.get("projectors", "").split(",") if p]

    def close(self) -> None:
        self._closing.set()
        self._connected.clear()
        if self._port is not None:
            try:
                self._port.close()
            except (OSError, serial.SerialException):
                pass
        if self._reader is not None:
            self._reader.join(timeout=2)

    def _open(self) -> None:
        port = serial.serial_for_url(self.url, do_not_open=True, baudrate=self.baudrate, timeout=0.05)
        # No reset on open: boards that reset on DTR (Arduino style) keep running.
        port.dtr = False
        port.rts = False
        port.open()
        self._port = port
        self._needs_hello = True
        self._connected.set()

    def _read_loop(self) -> None:
        buf = b""
        backoff = 0.1
        while not self._closing.is_set():
            if not self._connected.is_set():
                try:
                    self._open()
                    self.reconnects += 1
                    backoff = 0.1
                    buf = b""
                except (OSError, serial.SerialException) as exc:
                    self.last_error = f"reconnecting: {exc}"
                    time.sleep(backoff)
                    backoff = min(2 * backoff, 2.0)
                    continue
            try:
                data = self._port.read(max(1, self._port.in_waiting))
                if not data and self.url.startswith("socket://") and not self._socket_alive():
                    raise serial.SerialException("connection closed by the controller")
            except (OSError, serial.SerialException, TypeError, AttributeError) as exc:
                if self._closing.is_set():
                    return
                self.last_error = f"disconnected: {exc}"
                self._connected.clear()
                try:
                    self._port.close()
                except (OSError, serial.SerialException):
                    pass
                continue
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                self._dispatch(line)

    def _socket_alive(self) -> bool:
        """pyserial's socket:// read returns b'' both on timeout and on a closed peer."""
        sock = getattr(self._port, "_socket", None)
        if sock is None:
            return False
        try:
            import socket as _s
            sock.setblocking(False)
            try:
                peek = sock.recv(1, _s.MSG_PEEK)
            finally:
                sock.setblocking(True)
                sock.settimeout(0.05)
            return peek != b""
        except BlockingIOError:
            return True
        except OSError:
            return False

    def _dispatch(self, line: bytes) -> None:
        if not line.strip():
            return
        try:
            reply = parse_reply(unframe(line, self.protocol))
        except FrameError:
            try:  # the answer to HELLO comes in version 1's framing
                reply = parse_reply(unframe(line, 1))
                if not (reply.kind in ("ok", "err") and reply.seq == 0):
                    raise FrameError("only HELLO's answer in version 1 framing")
            except FrameError:
                self.corrupt_lines += 1  # an answer we cannot trust is one we did not get
                return
        if reply.kind == "ok" and reply.seq == 0:
            # Switch here, in the reader, before the next line the controller sends.
            self.protocol = int(reply.fields.get("protocol", "1"))
        if reply.kind == "alarm":
            self.alarm = reply.text
            if reply.text == "estop":
                with self._estop_changed:
                    self.estop_confirmed = True
                    self._estop_changed.notify_all()
            return
        with self._reply_cond:
            if self._pending is not None and (reply.seq == self._pending or reply.kind == "rs") \
                    and reply.kind in ("ok", "err", "rs"):
                self._reply = reply
                self._reply_cond.notify_all()
                return
        move = self._moves.get(reply.seq)
        if move is None:
            return
        if reply.kind == "done":
            move._set(MoveState.DONE)
        elif reply.kind == "err" and reply.code == ERR_HALTED:
            move._set(MoveState.CANCELLED, reply.text)
        elif reply.kind == "ok" and move.state in (MoveState.SENT, MoveState.UNKNOWN):
            move._set(MoveState.ACCEPTED)

    # ----- requests -----------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        if not self._connected.wait(self.reconnect_s):
            raise LinkError(f"{self.url}: not connected ({self.last_error})")
        try:
            with self._write_lock:
                self._port.write(data)
                self._port.flush()
        except (OSError, serial.SerialException) as exc:
            self._connected.clear()
            raise LinkError(f"{self.url}: write failed: {exc}") from exc

    def _exchange(self, seq: int, line: bytes, timeout_s: float | None = None) -> Reply | None:
        """Write a line and wait for its ok/err/rs; None on timeout."""
        with self._reply_cond:
            self._pending, self._reply = seq, None
        try:
            self._write(line)
            with self._reply_cond:
                self._reply_cond.wait_for(lambda: self._reply is not None, timeout_s or self.reply_timeout_s)
                return self._reply
        finally:
            with self._reply_cond:
                self._pending = None

    def _hello(self) -> None:
        asked = str(PROTOCOL_VERSION)
        for _ in range(self.retries + 1):
            reply = self._exchange(0, Command(0, "HELLO", (asked,) if asked != "1" else ()).encode(1))
            if reply is not None and reply.kind == "err":
                asked = "1"  # an old controller that takes no version: plain HELLO, version 1
                continue
            if reply is not None and reply.kind == "ok":
                self.info = reply.fields
                nxt = int(self.info.get("next", "1"))
                self._seq = itertools.count(max(nxt, next(self._seq)))
                self._needs_hello = False
                return
        raise LinkError(f"{self.url}: no answer to HELLO")

    def _query_state(self, seq: int) -> str | None:
        """The controller's record of an earlier command, or None if it does not answer."""
        for attempt in range(self.retries + 1):
            q = next(self._seq)
            # A slow line gets slower answers: wait longer at each try.
            reply = self._exchange(q, Command(q, "QUERY", (str(seq),)).encode(self.protocol),
                                   self.reply_timeout_s * 2 ** (attempt + 1))
            if reply is not None and reply.kind == "ok":
                return reply.fields.get("state")
        return None

    def _request(self, name: str, *args: str, on_seq=None) -> Reply:
        """Send one command exactly once and return its ok/err reply.

        Raises:
            LinkError: no definite answer after the retries; the outcome is unknown.
        """
        with self._cmd_lock:
            if self._needs_hello:
                self._hello()
            seq = next(self._seq)
            if on_seq is not None:
                on_seq(seq)
            line = Command(seq, name, args).encode(self.protocol)
            command = " ".join((name, *args))
            sends = 0
            while True:
                reply = self._exchange(seq, line)
                sends += 1
                if reply is not None and reply.kind in ("ok", "err"):
                    return reply
                if reply is not None and reply.kind == "rs":
                    if sends > self.retries:
                        raise LinkError(f"N{seq} {command}: corrupted {sends} times")
                    continue
                # Timeout: never resend blindly; ask what became of it first.
                if self._needs_hello:
                    self._hello()
                state = self._query_state(seq)
                if state is None:
                    raise LinkError(f"N{seq} {command}: no answer, and no answer to QUERY")
                if state == "unknown":
                    if sends > self.retries:
                        raise LinkError(f"N{seq} {command}: never arrived after {sends} sends")
                    continue  # it never arrived: the same line, same number, is safe
                if state == "refused":
                    continue  # the controller repeats its stored err for a duplicate
                if state == "cancelled":
                    return Reply("err", seq, f"{ERR_HALTED} cancelled")
                return Reply("ok", seq)

    # ----- commands -----------------------------------------------------------------
    def move(self, arm: str, rotvec_deg, translation_mm) -> Move:
        """Send a move; returns once it is accepted, refused or of unknown outcome."""
        rot = tuple(float(v) for v in rotvec_deg)
        trans = tuple(float(v) for v in translation_mm)
        move = Move(arm, rot, trans)
        move.expected_s = self.expected_s(rot, trans)

        def register(seq: int) -> None:
            move.seq = seq
            self._moves[seq] = move
            move._set(MoveState.SENT)

        try:
            reply = self._request("MOVE", arm, *(f"{v:.6f}" for v in (*rot, *trans)), on_seq=register)
        except LinkError as exc:
            move._set(MoveState.UNKNOWN, str(exc))
            return move
        if reply.kind == "ok":
            if move.state == MoveState.SENT:
                move._set(MoveState.ACCEPTED)
        elif reply.code == ERR_HALTED:
            move._set(MoveState.CANCELLED, reply.text)
        else:
            move._set(MoveState.REFUSED, reply.text)
        return move

    def expected_s(self, rotvec_deg, translation_mm) -> float:
        """How long the arms take for a move at their speeds (the slower of turning and moving)."""
        return max(float(np.linalg.norm(translation_mm)) / self.speed_mm_s,
                   float(np.linalg.norm(rotvec_deg)) / self.speed_deg_s, 0.05)

    def wait(self, move: Move, timeout_s: float | None = None) -> MoveState:
        """Wait until the move is done, cancelled or known to be stuck.

        When its ``done`` is due and has not come, the host asks ``QUERY`` (the line may
        have been lost); a motion still running past ``expected * margin + slack`` (or
        ``timeout_s``) becomes ``unknown``, with the reason.
        """
        budget = timeout_s if timeout_s is not None else move.expected_s * self.done_margin + self.done_slack_s
        deadline = time.monotonic() + budget
        next_check = time.monotonic() + move.expected_s + 0.3
        while not move.state.final:
            now = time.monotonic()
            wake = min(deadline, next_check)
            if now < wake:
                move.changed.wait(wake - now)
                move.changed.clear()
                continue
            try:
                with self._cmd_lock:
                    if self._needs_hello:
                        self._hello()
                    state = self._query_state(move.seq)
            except LinkError as exc:
                state, self.last_error = None, str(exc)
            if state == "done":
                move._set(MoveState.DONE)
            elif state == "cancelled":
                move._set(MoveState.CANCELLED, "halted (learned by QUERY)")
            elif now >= deadline:
                why = f"the controller says {state}" if state else f"no answer ({self.last_error})"
                move._set(MoveState.UNKNOWN, f"motion not finished after {budget:.1f} s: {why}")
            next_check = now + max(0.3, move.expected_s / 4)
        return move.state

    def status(self) -> dict:
        """The controller's STATUS, parsed: state, done, queue, alarm, poses, projectors."""
        reply = self._request("STATUS")
        f = reply.fields
        out = {"state": f.get("state"), "done": int(f.get("done", 0)), "queue": int(f.get("queue", 0)),
               "alarm": None if f.get("alarm", "-") == "-" else f.get("alarm"), "poses": {},
               "projectors": {}}
        for key, value in f.items():
            if key not in ("state", "done", "queue", "alarm", "proj") and "," in value:
                out["poses"][key] = parse_pose(value)
        for item in f.get("proj", "").split(","):
            if ":" in item:
                name, on = item.split(":")
                out["projectors"][name] = on == "1"
        return out

    def query(self, seq: int) -> str | None:
        """What the controller knows of command ``seq``: unknown, queued, moving, done,
        refused or cancelled; None if it does not answer."""
        with self._cmd_lock:
            if self._needs_hello:
                self._hello()
            return self._query_state(seq)

    def set_projector(self, name: str, on: bool) -> None:
        reply = self._request("PROJ", name, str(int(on)))
        if reply.kind != "ok":
            raise LinkError(f"projector {name}: {reply.text}")

    def stop(self) -> None:
        self._request("STOP")

    def reset(self) -> None:
        """Clear the controller's alarm (after an e-stop)."""
        reply = self._request("RESET")
        if reply.kind == "ok":
            self.alarm = None

    def estop(self, *, confirm_within_s: float = 0.2, give_up_s: float = 10.0) -> None:
        """Emergency stop: the realtime byte, written at once, past any command in flight.

        Returns at once. Until the controller answers ``alarm estop``, a watcher sends the
        byte again and a ``STOP`` line every ``confirm_within_s`` (a byte lost on the line
        must not leave an arm moving), for up to ``give_up_s``; ``estop_confirmed`` says
        which (False meanwhile and after giving up).

        Raises:
            LinkError: the byte could not be written (the watcher goes on trying).
        """
        with self._estop_changed:
            self._estop_generation += 1
            self.estop_confirmed = False
            if self._estop_watch is None or not self._estop_watch.is_alive():
                self._estop_watch = threading.Thread(target=self._confirm_estop, args=(confirm_within_s, give_up_s),
                                                     name="estop-confirm", daemon=True)
                self._estop_watch.start()
            self._estop_changed.notify_all()
        self._send_estop_byte()

    def _send_estop_byte(self) -> None:
        port = self._port
        if port is None:
            raise LinkError(f"{self.url}: not connected")
        try:
            with self._write_lock:
                port.write(ESTOP_BYTE)
                port.flush()
        except (OSError, serial.SerialException) as exc:
            raise LinkError(f"{self.url}: e-stop write failed: {exc}") from exc

    def _confirm_estop(self, period_s: float, give_up_s: float) -> None:
        deadline = time.monotonic() + give_up_s
        with self._estop_changed:
            while not self._closing.is_set():
                if self.estop_confirmed:
                    return
                generation = self._estop_generation
                if not self._estop_changed.wait_for(
                        lambda: self.estop_confirmed or self._estop_generation != generation, period_s):
                    if time.monotonic() > deadline:
                        self.last_error = f"e-stop not confirmed by the controller within {give_up_s:.0f} s"
                        return
                    self._estop_changed.release()
                    try:  # outside the condition: the reader must be free to confirm meanwhile
                        self._send_estop_byte()
                        # A STOP line too, framed and numbered, without waiting for its answer
                        # behind a command in flight.
                        self._write(Command(next(self._seq), "STOP", ()).encode(self.protocol))
                    except LinkError as exc:
                        self.last_error = f"e-stop resend: {exc}"
                    finally:
                        self._estop_changed.acquire()
                elif self._estop_generation != generation:
                    deadline = time.monotonic() + give_up_s
