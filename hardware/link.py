"""The host side of the controller protocol: exactly-once moves over any pyserial URL.

``ControllerLink(url)`` speaks it over any pyserial URL (``hardware.line``). Every outcome
becomes a clear state of the move (``hardware.motion``), with the reason.

With a version 3 controller (PROTOCOL.md) the link also knows what it drives (``CAPS``:
``models``), sends absolute guarded moves (``MOVETO``), homes (``home``), writes the
dead-man heartbeat from a thread of its own, and tells a restarted controller from the
same one by its boot id: a restart makes every move not yet final ``unknown``, never
resent, and sets ``restart``, the reason the station faults with.
"""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np

from hardware.estop import EStopSender
from hardware.line import LinkError, SerialLine
from hardware.motion import Move, MoveState
from hardware.protocol import (DEFAULT_HEARTBEAT_MS, ERR_HALTED, ERR_NO_SESSION, ESTOP_BYTE, HEARTBEAT_BYTE,
                               PROTOCOL_VERSION, Command, FrameError, Reply, format_numbers, frame, parse_reply,
                               parse_status, sign, signed, unframe)
from vision.positioner import ArmModel, CapsError, free_model

LIVENESS_S = 1.0  # silence after which the link asks the controller whether it is there
LATE_KEPT = 16  # late answers kept for the requests still in progress
UNRESPONSIVE_S = 3.0  # silence, with a request unanswered, that makes the controller unresponsive
# A motion past its budget still counts while its arm's position keeps changing between
# looks this far apart, up to this many budgets in all.
PROGRESS_LOOK_S, PROGRESS_CAP = 1.0, 5.0


class ControllerRestarted(LinkError):
    """The controller started anew (another boot id): nothing in flight is sent again."""


class ControllerLink:
    """A connection to the arms' controller.

    Args:
        url: Any pyserial URL.
        reply_timeout_s: Wait for an ``ok``/``err``/``rs`` before asking ``QUERY``.
        retries: Resends after ``rs`` or an ``unknown`` query, and unanswered queries,
            before giving up on a command.
        speed_mm_s, speed_deg_s: The arms' speeds, to expect when a ``done`` is due.
            (A version 3 controller's ``CAPS`` replaces them.)
        done_margin, done_slack_s: A ``done`` is overdue after ``expected * margin + slack``.
        reconnect_s: Longest wait for the port to come back before a command fails.
        heartbeat_ms: The dead-man period asked of a version 3 controller (0: none).
        write_timeout_s: A write that blocks this long (a controller that stops reading)
            fails, and the link says so, instead of holding anything up.
    """

    def __init__(self, url: str, *, reply_timeout_s: float = 0.5, retries: int = 3,
                 speed_mm_s: float = 20.0, speed_deg_s: float = 5.0, done_margin: float = 3.0,
                 done_slack_s: float = 2.0, reconnect_s: float = 5.0, baudrate: int = 115200,
                 heartbeat_ms: int = DEFAULT_HEARTBEAT_MS, write_timeout_s: float = 0.5):
        self.url = url
        self.heartbeat_ms = heartbeat_ms
        self.write_timeout_s = write_timeout_s
        self._line = SerialLine(url, on_line=self._dispatch, on_open=self._opened, on_error=self._error,
                                baudrate=baudrate, reconnect_s=reconnect_s, write_timeout_s=write_timeout_s)
        self.boot: str | None = None  # the controller's boot id (version 3), from HELLO
        self.restart: str | None = None  # why the station must fault: a restart seen, until acknowledged
        self.restarts = 0
        self.models: dict[str, ArmModel] = {}
        self.homed: dict[str, bool] = {}
        self._positions: dict[str, np.ndarray] = {}
        self._acked = 0  # the highest sequence number the controller answered
        self._heartbeat: threading.Thread | None = None
        self._keeper: threading.Thread | None = None
        self._reopened = threading.Event()
        self._restart_lock = threading.Lock()
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.speed_mm_s = speed_mm_s
        self.speed_deg_s = speed_deg_s
        self.done_margin = done_margin
        self.done_slack_s = done_slack_s
        self.reconnect_s = reconnect_s
        self.alarm: str | None = None
        self.info: dict[str, str] = {}
        self.corrupt_lines = 0
        self.last_error = ""
        self._closing = threading.Event()
        self._cmd_lock = threading.Lock()
        self._estop = EStopSender(lambda: self._line.write_now(ESTOP_BYTE), self._resend_estop, self._error,
                                  self._closing)
        self.unresponsive = ""  # why the controller is taken as not answering, or ""
        self._reply_cond = threading.Condition()
        self._pending: int | None = None
        self._late: dict[int, Reply] = {}  # answers that came after their wait ended, newest last
        self._reply: Reply | None = None
        self._moves: dict[int, Move] = {}
        self._seq = itertools.count(1)
        self._needs_hello = True
        self.protocol = 1  # the framing in use: 2 (CRC-16) once the controller's HELLO says so

    # ----- connection ---------------------------------------------------------------
    def connect(self) -> dict[str, str]:
        """Open the port, start reading, and shake hands. Returns the controller's HELLO fields."""
        self._line.open()
        with self._cmd_lock:
            self._hello()
        self._learn()
        self._keeper = threading.Thread(target=self._keep, name="controller-keeper", daemon=True)
        self._keeper.start()
        if self.protocol >= 3 and self.heartbeat > 0:
            self._heartbeat = threading.Thread(target=self._beat, name="controller-heartbeat", daemon=True)
            self._heartbeat.start()
        return self.info

    @property
    def heartbeat(self) -> float:
        """The dead-man period in force, in seconds (0: none)."""
        return int(self.info.get("heartbeat_ms", "0")) / 1000.0

    def _learn(self) -> None:
        """What each arm is (``CAPS``, or a free model for a version 2 controller) and where."""
        for arm in self.arms:
            if self.protocol >= 3:
                reply = self._request("CAPS", arm)
                if reply.kind != "ok":
                    raise LinkError(f"{self.url}: CAPS {arm}: {reply.text}")
                try:
                    self.models[arm] = ArmModel.from_caps(reply.fields)
                except CapsError as exc:
                    raise LinkError(f"{self.url}: {exc}") from None
            else:
                self.models[arm] = free_model(arm, speed_deg_s=self.speed_deg_s, speed_mm_s=self.speed_mm_s)
        self.read_status()

    def _beat(self) -> None:
        """The dead-man heartbeat, every third of its period, past any command in flight."""
        period = self.heartbeat / 3
        while not self._closing.wait(period):
            if not self._line.connected or self.protocol < 3:
                continue
            try:
                self._line.write_now(HEARTBEAT_BYTE)
            except LinkError as exc:
                # The next beat goes to the port reopened; the thread never ends on it.
                self.last_error = f"heartbeat: {exc}"

    def _keep(self) -> None:
        """After the port came back, shake hands at once: a controller that restarted
        meanwhile (a USB device re-enumerating) is known now, not at the next command.
        And the controller's liveness: after ``LIVENESS_S`` of silence with no command in
        flight, a ``STATUS`` (``_exchange`` tells the silence)."""
        while not self._closing.is_set():
            if not self._reopened.wait(LIVENESS_S / 2):
                if time.monotonic() - self._line.last_heard > LIVENESS_S and self._cmd_lock.acquire(blocking=False):
                    self._cmd_lock.release()
                    try:
                        self.read_status()  # unanswered, it makes ``unresponsive`` say so
                    except LinkError:
                        pass
                continue
            self._reopened.clear()
            try:
                with self._cmd_lock:
                    if self._needs_hello and not self._closing.is_set():
                        self._hello()
            except LinkError as exc:
                self.last_error = f"handshake after reconnecting: {exc}"

    def position(self, arm: str) -> np.ndarray:
        """The arm's position as its controller last reported it (its last ``STATUS``), in
        the arm's own terms (``models[arm]``)."""
        return self._positions[arm].copy()

    def describe(self) -> dict:
        """The controller as ``/status`` shows it."""
        arms = []
        for arm, model in self.models.items():
            q = self._positions.get(arm)
            arms.append({"arm": arm, "kind": model.kind, "mechanism": model.mechanism, "axes": list(model.axes),
                         "homed": self.homed.get(arm, not model.homing),
                         "position": None if q is None else [round(float(v), 6) for v in q]})
        return {"url": self.url, "kind": "serial", "protocol": self.protocol, "boot": self.boot,
                "build": self.info.get("build"), "connected": self.connected, "alarm": self.alarm,
                "estop_confirmed": self.estop_confirmed, "heartbeat_ms": int(self.heartbeat * 1000),
                "reconnects": self.reconnects, "corrupt_lines": self.corrupt_lines, "last_error": self.last_error,
                "restart": self.restart, "unresponsive": self.unresponsive, "arms": arms}

    def acknowledge_restart(self) -> None:
        """The operator has seen the restart (a release): the link forgets it."""
        self.restart = None

    @property
    def connected(self) -> bool:
        return self._line.connected

    @property
    def reconnects(self) -> int:
        """How often the port was lost and opened again."""
        return self._line.reconnects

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
        self._reopened.set()  # wakes the keeper, which then sees the closing
        self._line.close()
        for thread in (self._heartbeat, self._keeper):
            if thread is not None:
                thread.join(timeout=2)

    def _opened(self) -> None:
        """The port (re)opened: the controller may have restarted meanwhile (a USB device
        re-enumerating), so the handshake comes before anything else, at once (``_keep``)."""
        self._needs_hello = True
        self._reopened.set()

    def _error(self, what: str) -> None:
        self.last_error = what

    def _dispatch(self, line: bytes) -> None:
        self.unresponsive = ""
        if not line.strip():
            return
        try:
            reply = parse_reply(unframe(line, self.protocol))
        except FrameError:
            try:  # HELLO's answer, a restarted controller's boot line and E10 come in version 1's framing
                reply = parse_reply(unframe(line, 1))
                if not (reply.kind in ("ok", "err") and reply.seq == 0 or reply.kind == "boot"
                        or reply.kind == "err" and reply.code == ERR_NO_SESSION):
                    raise FrameError("only HELLO's answer, boot and E10 in version 1 framing")
            except FrameError:
                self.corrupt_lines += 1  # an answer we cannot trust is one we did not get
                return
        if reply.kind == "ok" and reply.seq == 0:
            body, valid = signed(f"ok N0 {reply.text}")
            reply = parse_reply(body)
            claimed = reply.fields.get("protocol", "1")
            if not claimed.isdigit() or int(claimed) >= 3 and not valid:
                self.corrupt_lines += 1  # version 3 signs HELLO's answer: unsigned or wrong, not taken
                return
            # Switch here, in the reader, before the next line the controller sends.
            self.protocol = int(claimed)
        if reply.kind == "boot" or reply.kind == "err" and reply.code == ERR_NO_SESSION:
            # Before this host's first HELLO, a boot line is only the controller's start.
            if self.boot is not None:
                words = dict(w.split("=", 1) for w in reply.text.split() if "=" in w)
                self._restarted(reply.text.split()[0] if reply.kind == "boot" else words.get("boot"))
                self.protocol = 1  # its session is gone: HELLO again, in version 1 framing
            if reply.kind == "boot":
                return
        if reply.kind in ("ok", "err", "done") and reply.seq:
            self._acked = max(self._acked, reply.seq)
        if reply.kind == "alarm":
            self.alarm = reply.text
            if reply.text == "estop":
                self._estop.confirm()
            return
        with self._reply_cond:
            if self._pending is not None and (reply.seq == self._pending or reply.kind == "rs") \
                    and reply.kind in ("ok", "err", "rs"):
                self._reply = reply
                self._reply_cond.notify_all()
                return
            if reply.kind in ("ok", "err") and reply.seq and reply.code != ERR_NO_SESSION:
                # An answer that came after its wait ended (a slow controller): kept, so that
                # the request still in progress takes it instead of sending again.
                self._late[reply.seq] = reply
                while len(self._late) > LATE_KEPT:
                    self._late.pop(next(iter(self._late)))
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
        if not self._line.wait_connected(self.reconnect_s):
            raise LinkError(f"{self.url}: not connected ({self.last_error})")
        self._line.write(data)

    def _exchange(self, seq: int, line: bytes, timeout_s: float | None = None) -> Reply | None:
        """Write a line and wait for its ok/err/rs; None on timeout (and, with nothing heard
        from the controller for ``UNRESPONSIVE_S``, ``unresponsive`` says so: a late answer
        on a busy machine is not silence)."""
        with self._reply_cond:
            self._pending, self._reply = seq, None
        try:
            self._write(line)
            with self._reply_cond:
                self._reply_cond.wait_for(lambda: self._reply is not None, timeout_s or self.reply_timeout_s)
                reply = self._reply
            silent = time.monotonic() - self._line.last_heard
            if reply is None and silent > UNRESPONSIVE_S:
                self.unresponsive = f"controller {self.url} does not answer (nothing heard for {silent:.1f} s)"
            return reply
        finally:
            with self._reply_cond:
                self._pending = None

    def _late_answer(self, seq: int) -> Reply | None:
        """The ok/err of ``seq`` if it came after its wait had ended."""
        with self._reply_cond:
            return self._late.pop(seq, None)

    def _restarted(self, boot: str | None, evidence: str = "") -> None:
        """A controller that started anew: every move not final is unknown, for good.

        Args:
            boot: Its new boot id (None: a version 2 controller, which has none).
            evidence: How it was told, when not by the boot id.
        """
        with self._restart_lock:
            if boot is not None and boot == self.boot:
                return
            why = f"controller {self.url} restarted ({evidence or f'boot {self.boot or 0} -> {boot}'})"
            self.boot = boot
            self.restarts += 1
            self._needs_hello = True
            # In flight, or unknown and not yet resolved: a restart leaves them unknown for good.
            affected = [m for m in self._moves.values()
                        if not m.state.final or m.state == MoveState.UNKNOWN and not m.settled]
            for m in affected:
                m._set(MoveState.UNKNOWN, f"{why} during this move: not sent again; check the arm", settle=True)
            moves = ", ".join(f"N{m.seq} {m.kind} of arm {m.arm}" for m in affected) or "none in progress"
            self.restart = f"{why}; moves affected: {moves}; re-measure before anything moves again"
            self.last_error = why

    def _hello(self) -> None:
        """The handshake. Version 3 signs HELLO and its answer (``protocol.sign``); an older
        controller's answer, checked by the XOR alone, is taken when the same comes twice."""
        asked = str(PROTOCOL_VERSION)
        unsigned = None  # an older controller's answer, until it comes again
        for _ in range(2 * (self.retries + 1)):
            args = (asked, f"heartbeat_ms={self.heartbeat_ms}") if asked == "3" else (asked,) if asked != "1" else ()
            body = Command(0, "HELLO", args).body
            reply = self._exchange(0, frame(sign(body) if asked == "3" else body, 1))
            if reply is not None and reply.kind == "err":
                asked = "1"  # an old controller that takes no version: plain HELLO, version 1
                continue
            if reply is None or reply.kind != "ok":
                continue
            if int(reply.fields.get("protocol", "1")) < 3 and reply.text != unsigned:
                unsigned = reply.text
                continue
            self.protocol = int(reply.fields.get("protocol", "1"))
            self.info = reply.fields
            nxt = int(self.info.get("next", "1"))
            boot = self.info.get("boot")
            if boot is not None and self.boot is not None and boot != self.boot:
                self._restarted(boot)
            elif boot is None and nxt <= self._acked:
                # A version 2 controller has no boot id, but one that forgot the numbers it
                # answered has restarted all the same.
                self._restarted(None, f"it says next={nxt} after answering N{self._acked}; "
                                      "a version 2 controller has no boot id")
            self.boot = boot
            self._acked = min(self._acked, nxt - 1)
            self._seq = itertools.count(max(nxt, next(self._seq)))
            self._needs_hello = False
            return
        raise LinkError(f"{self.url}: no answer to HELLO")

    def _query_state(self, seq: int) -> str | None:
        """The controller's record of an earlier command, or None if it does not answer.

        Raises:
            ControllerRestarted: the controller has restarted since (its boot id changed):
                what it says of the command says nothing of its fate.
        """
        for attempt in range(self.retries + 1):
            q = next(self._seq)
            # A slow line gets slower answers: wait longer at each try.
            reply = self._exchange(q, Command(q, "QUERY", (str(seq),)).encode(self.protocol),
                                   self.reply_timeout_s * 2 ** (attempt + 1))
            if reply is not None and reply.kind == "ok":
                boot = reply.fields.get("boot")
                if boot is not None and boot != self.boot:
                    self._restarted(boot)
                if self.restart is not None and self._moves.get(seq) is not None and self._moves[seq].settled:
                    raise ControllerRestarted(self.restart)
                return reply.fields.get("state")
            if reply is not None and reply.code == ERR_NO_SESSION:
                raise ControllerRestarted(self.restart or f"controller {self.url} restarted")
        return None

    def _request(self, name: str, *args: str, on_seq=None, motion: bool = False) -> Reply:
        """Send one command exactly once and return its ok/err reply.

        Args:
            motion: A command that moves an arm: after a controller's restart it is never
                sent again (others are sent again once the session is back).

        Raises:
            ControllerRestarted: a motion command met a restarted controller.
            LinkError: no definite answer after the retries; the outcome is unknown.
        """
        with self._cmd_lock:
            if self._needs_hello:
                self._hello()
            if motion and self.restart is not None:
                raise ControllerRestarted(f"not sent: {self.restart} (release after checking the arms)")
            seq = next(self._seq)
            if on_seq is not None:
                on_seq(seq)
            line = Command(seq, name, args).encode(self.protocol)
            command = " ".join((name, *args))
            sends = 0
            while True:
                reply = self._exchange(seq, line)
                sends += 1
                if reply is not None and reply.code == ERR_NO_SESSION:
                    # The controller restarted: this line was not executed. A motion is
                    # never sent again; anything else, once the session is back.
                    self._hello()
                    if motion or sends > self.retries:
                        raise ControllerRestarted(self.restart or f"controller {self.url} restarted")
                    seq = next(self._seq)
                    if on_seq is not None:
                        on_seq(seq)
                    line = Command(seq, name, args).encode(self.protocol)
                    continue
                if reply is not None and reply.kind in ("ok", "err"):
                    return reply
                if reply is not None and reply.kind == "rs":
                    if sends > self.retries:
                        raise LinkError(f"N{seq} {command}: corrupted {sends} times")
                    continue
                # Timeout: never resend blindly; ask what became of it first (unless its
                # answer came late meanwhile).
                late = self._late_answer(seq)
                if late is not None:
                    return late
                if self._needs_hello:
                    self._hello()
                if motion and self.restart is not None and self._moves.get(seq) is not None \
                        and self._moves[seq].settled:
                    raise ControllerRestarted(self.restart)
                try:
                    state = self._query_state(seq)
                except ControllerRestarted:
                    raise
                except LinkError:
                    # The port failed under the QUERY (a USB device gone as its controller
                    # restarted): once it is back, the handshake tells a restart (never a
                    # resend), and the QUERY is asked again.
                    if not self._line.wait_connected(self.reconnect_s):
                        raise
                    self._hello()
                    if motion and self.restart is not None and self._moves.get(seq) is not None \
                            and self._moves[seq].settled:
                        raise ControllerRestarted(self.restart) from None
                    state = self._query_state(seq)
                late = self._late_answer(seq)
                if late is not None:
                    return late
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
    def move(self, arm: str, rotvec_deg, translation_mm, *, target=None, start=None,
             tol: tuple[float, float] = (1e-3, 1e-3)) -> Move:
        """Send a move; returns once it is accepted, refused or of unknown outcome.

        Args:
            arm: The arm.
            rotvec_deg, translation_mm: The base-frame delta (``MOVE``).
            target, start: The arm's position after and before (its own terms): sent as
                ``MOVETO target FROM start TOL`` when the controller speaks version 3.
            tol: ``MOVETO``'s ``TOL``, (deg, mm): how far from ``start`` the arm may be.
        """
        rot = tuple(float(v) for v in rotvec_deg)
        trans = tuple(float(v) for v in translation_mm)
        move = Move(arm, rot, trans)
        if self.protocol >= 3 and target is not None:
            move.kind, move.target = "MOVETO", tuple(float(v) for v in target)
            args = (arm, format_numbers(target), "FROM", format_numbers(start), "TOL", f"{tol[0]:.6f}", f"{tol[1]:.6f}")
            move.expected_s = self.models[arm].duration_s(start, target)
        else:
            args = (arm, *(f"{v:.6f}" for v in (*rot, *trans)))
            move.expected_s = self.expected_s(rot, trans)
        return self._motion(move, args)

    def home(self, arm: str) -> Move:
        """Home an arm (version 3): returns once accepted, refused or of unknown outcome."""
        model = self.models[arm]
        move = Move(arm, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), kind="HOME")
        span = np.asarray(model.upper) - np.asarray(model.lower)
        move.expected_s = model.duration_s(np.zeros(len(span)), np.where(np.isfinite(span), span, 0.0))
        return self._motion(move, (arm,))

    def _motion(self, move: Move, args: tuple[str, ...]) -> Move:
        def register(seq: int) -> None:
            move.seq = seq
            self._moves[seq] = move
            move._set(MoveState.SENT)

        try:
            reply = self._request(move.kind, *args, on_seq=register, motion=True)
        except ControllerRestarted as exc:
            if move.state == MoveState.QUEUED:  # never sent
                move._set(MoveState.REFUSED, str(exc), settle=True)
            elif not move.state.final:
                move._set(MoveState.UNKNOWN, str(exc), settle=True)
            return move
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
        """How long the arms take for a delta move at their speeds (the slower of turning and moving)."""
        return max(float(np.linalg.norm(translation_mm)) / self.speed_mm_s,
                   float(np.linalg.norm(rotvec_deg)) / self.speed_deg_s, 0.05)

    def wait(self, move: Move, timeout_s: float | None = None) -> MoveState:
        """Wait until the move is done, cancelled or known to be stuck.

        When its ``done`` is due and has not come, the host asks ``QUERY`` (the line may
        have been lost); a motion still running past ``expected * margin + slack`` (or
        ``timeout_s``) becomes ``unknown``, with the reason, unless the arm is still getting
        somewhere: its position, read each ``PROGRESS_LOOK_S``, still changing (a slow motion:
        a loaded simulator, an acceleration slower than assumed, not a stuck one), up to
        ``PROGRESS_CAP`` times the budget.
        """
        budget = timeout_s if timeout_s is not None else move.expected_s * self.done_margin + self.done_slack_s
        deadline = time.monotonic() + budget
        last_chance = time.monotonic() + PROGRESS_CAP * budget
        seen: np.ndarray | None = None  # the arm's position at the last look past the deadline
        next_check = time.monotonic() + move.expected_s + 0.3
        while not move.state.final:
            now = time.monotonic()
            wake = min(deadline, next_check)
            if now < wake:
                move.changed.wait(wake - now)
                move.changed.clear()
                continue
            if move.state.final:
                break
            try:
                with self._cmd_lock:
                    if self._needs_hello:
                        self._hello()
                    if move.state.final:
                        break
                    state = self._query_state(move.seq)
            except ControllerRestarted:
                break  # the move is unknown for good (set when the restart was seen)
            except LinkError as exc:
                state, self.last_error = None, str(exc)
            if state == "done":
                move._set(MoveState.DONE)
            elif state == "cancelled":
                move._set(MoveState.CANCELLED, "halted (learned by QUERY)")
            elif now >= deadline:
                position = self._position_of(move.arm) if state == "moving" and now < last_chance else None
                if position is not None and (seen is None or not np.array_equal(position, seen)):
                    seen, deadline = position, now + PROGRESS_LOOK_S
                else:
                    why = f"the controller says {state}" if state else f"no answer ({self.last_error})"
                    move._set(MoveState.UNKNOWN, f"motion not finished after {budget:.1f} s"
                              + (" and no longer getting anywhere" if seen is not None else "") + f": {why}")
            next_check = now + max(0.3, move.expected_s / 4)
        return move.state

    def _position_of(self, arm: str) -> np.ndarray | None:
        try:
            return self.read_status()["positions"].get(arm)
        except LinkError:
            return None

    def read_status(self) -> dict:
        """The controller's STATUS, parsed: state, done, queue, alarm, each arm's position
        (and a cartesian arm's pose), homed, projectors; it refreshes ``position``.

        Raises:
            LinkError: no answer, or an answer that is not a STATUS (named).
        """
        reply = self._request("STATUS")
        boot = reply.fields.get("boot")
        if boot is not None and self.boot is not None and boot != self.boot:
            self._restarted(boot)
        try:
            out = parse_status(reply.fields, self.arms, {arm: m.kind for arm, m in self.models.items()})
        except ValueError as exc:
            raise LinkError(f"{self.url}: {exc}") from None
        out["positions"] = {arm: np.array(q) for arm, q in out["positions"].items()}
        self._positions.update(out["positions"])
        self.homed.update(out["homed"])
        return out

    def query(self, seq: int) -> str | None:
        """What the controller knows of command ``seq``: unknown, queued, moving, done,
        refused or cancelled; None if it does not answer."""
        with self._cmd_lock:
            if self._needs_hello:
                self._hello()
            return self._query_state(seq)

    def set_projector(self, name: str, on: bool) -> dict[str, int]:
        """Switch a projector; returns what version 3 answers of the switch (``exposures``,
        the camera trigger's counter, and ``t_us``, the controller's clock), else {}."""
        reply = self._request("PROJ", name, str(int(on)))
        if reply.kind != "ok":
            raise LinkError(f"projector {name}: {reply.text}")
        return {k: int(v) for k, v in reply.fields.items() if k in ("exposures", "t_us") and v.isdigit()}

    def trigger(self, period_ms: int) -> None:
        """Pulse the camera trigger output every ``period_ms`` (0: off; version 3)."""
        reply = self._request("TRIG", str(int(period_ms)))
        if reply.kind != "ok":
            raise LinkError(f"camera trigger: {reply.text}")

    def stop(self) -> None:
        self._request("STOP")

    def reset(self) -> None:
        """Clear the controller's alarm (after an e-stop)."""
        reply = self._request("RESET")
        if reply.kind == "ok":
            self.alarm = None

    def estop(self, *, confirm_within_s: float = 0.2, give_up_s: float = 10.0) -> None:
        """Emergency stop: the realtime byte, past any command in flight, from the e-stop's
        own thread (``hardware.estop``): returns at once, whatever the port does. Until the
        controller answers ``alarm estop`` the byte and a ``STOP`` line go again every
        ``confirm_within_s``, for up to ``give_up_s``; ``estop_confirmed`` says which (False
        meanwhile and after giving up).

        Raises:
            LinkError: the port is not open (the thread goes on trying when it comes back).
        """
        self._estop.press(confirm_within_s, give_up_s)
        if not self._line.connected:
            raise LinkError(f"{self.url}: not connected")

    @property
    def estop_confirmed(self) -> bool | None:
        """Whether the controller confirmed the last e-stop (None: none sent)."""
        return self._estop.confirmed

    def _resend_estop(self) -> None:
        """The byte again, and a STOP line, framed and numbered, without waiting for its
        answer behind a command in flight."""
        self._line.write_now(ESTOP_BYTE)
        self._write(Command(next(self._seq), "STOP", ()).encode(self.protocol))
