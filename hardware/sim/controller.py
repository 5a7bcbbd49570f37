"""The simulated controller: two arms behind the protocol of PROTOCOL.md.

It is reached through a pseudo-terminal (the host opens the pty's path with pyserial,
exactly as it opens ``/dev/ttyUSB0``) and, optionally, a TCP port for ``socket://``.
Motions take time and carry an actuation error; faults can be injected from tests and
from the command line.
"""

from __future__ import annotations

import math
import os
import select
import socket
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass

import numpy as np

from hardware.protocol import (ERR_ALARM, ERR_ARGS, ERR_FORMAT, ERR_HALTED, ERR_STEP, ERR_UNKNOWN,
                               ERR_WORKSPACE, ESTOP_BYTE, PROTOCOL_VERSION, FrameError, Reply,
                               format_pose, parse_command, unframe)
from hardware.sim.arms import SimArms
from vision.geometry import Transform, angle_between_deg, rotation_from_rotvec_deg


@dataclass
class Faults:
    """Faults to inject: tests, ``trussalign sim`` and the station config's ``[sim.faults]`` set them.

    Attributes:
        drop_rx: Probability that a received line loses one byte.
        corrupt_rx: Probability that a received line has one bit of one byte flipped.
        corrupt_tx: Probability that a sent line has one bit of one byte flipped.
        drop_tx: Probability that a sent line is lost whole.
        delay_s: Delay added to every reply.
        lose_next_done: Drop the next ``done`` line (the motion still finishes).
        stick_next_move: The next motion never finishes, until ``STOP`` or the e-stop.
        disconnect_mid_move: Halfway through the next motion, drop the TCP connection
            (the motion goes on, as a real controller's would).
        ignore_estop_bytes: How many of the next ``!`` bytes are lost on the line.
    """

    drop_rx: float = 0.0
    corrupt_rx: float = 0.0
    corrupt_tx: float = 0.0
    drop_tx: float = 0.0
    delay_s: float = 0.0
    lose_next_done: bool = False
    stick_next_move: bool = False
    disconnect_mid_move: bool = False
    ignore_estop_bytes: int = 0


@dataclass(frozen=True)
class FirmwareLimits:
    """What the controller refuses whatever the host sent."""

    max_step_deg: float = 10.0
    max_step_mm: float = 50.0
    workspace_mm: float = 150.0  # beam centre within this box half-size of its home
    max_tilt_deg: float = 30.0  # beam axis within this angle of its home direction


@dataclass
class Motion:
    """One accepted move."""

    seq: int
    arm: str
    commanded: Transform
    actual: Transform = None
    jitter: Transform = None
    start_pose: Transform = None
    started_s: float = 0.0
    duration_s: float = 0.0


@dataclass(frozen=True)
class ExecutedMotion:
    """A motion the arms really made (for tests: count them)."""

    seq: int
    arm: str
    completed: bool


class SimController:
    """The controller of two simulated arms.

    Args:
        arms: The arms' shared state.
        limits: Firmware limits.
        speed_mm_s: Translation speed.
        speed_deg_s: Rotation speed.
        actuation_error: Relative error of each move (standard deviation, e.g. 0.02 = 2 %).
        noise_mm, noise_deg: Repeatability: the gripper's noise per move (standard deviation
            per axis, in the beam's frame).
        seed: Seed of the actuation errors.
    """

    def __init__(self, arms: SimArms, *, limits: FirmwareLimits = FirmwareLimits(),
                 speed_mm_s: float = 20.0, speed_deg_s: float = 5.0, actuation_error: float = 0.02,
                 noise_mm: float = 0.01, noise_deg: float = 0.001, seed: int = 0, projectors: tuple[str, ...] = ("L1", "L2", "K1", "K2"),
                 max_protocol: int = PROTOCOL_VERSION):
        self.arms = arms
        self.limits = limits
        self.speed_mm_s = speed_mm_s
        self.speed_deg_s = speed_deg_s
        self.actuation_error = actuation_error
        self.noise_mm = noise_mm
        self.noise_deg = noise_deg
        self.faults = Faults()
        self.projectors = {name: True for name in projectors}
        self.executed: list[ExecutedMotion] = []
        self.state = "idle"
        self.alarm = "-"
        self._rng = np.random.default_rng(seed)
        self._outcomes: dict[int, str] = {}
        self._replies: dict[int, Reply] = {}
        self.max_protocol = max_protocol  # 1: a controller of before the CRC
        self.protocol = 1  # the framing in use, chosen by the host's HELLO
        self._queue: deque[Motion] = deque()
        self._current: Motion | None = None
        self._last_seq = 0
        self._last_done = 0
        self._rx = b""
        self._lock = threading.RLock()
        self._out: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pty_master: int | None = None
        self._pty_slave: int | None = None
        self._server: socket.socket | None = None
        self._client: socket.socket | None = None

    # ----- transports -------------------------------------------------------------
    def start_pty(self) -> str:
        """Open a pseudo-terminal pair and return the path the host should open."""
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        self._pty_master, self._pty_slave = master, slave
        self._ensure_thread()
        return os.ttyname(slave)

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

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        for fd in (self._pty_master, self._pty_slave):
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
            fds = []
            if self._pty_master is not None:
                fds.append(self._pty_master)
            if self._server is not None:
                fds.append(self._server)
            if self._client is not None:
                fds.append(self._client)
            readable, _, _ = select.select(fds, [], [], 0.005)
            for fd in readable:
                if fd is self._server:
                    self._accept()
                elif fd is self._client:
                    try:
                        data = self._client.recv(4096)
                    except OSError:
                        data = b""
                    if not data:
                        self._drop_client()
                    else:
                        self.feed(data)
                else:
                    try:
                        self.feed(os.read(fd, 4096))
                    except OSError:
                        pass
            self.tick(time.monotonic())
            self._flush()

    def _accept(self) -> None:
        conn, _ = self._server.accept()
        if self._client is not None:
            self._client.close()
        conn.setblocking(True)
        self._client = conn

    def _drop_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def _write(self, data: bytes) -> None:
        if self._pty_master is not None:
            os.write(self._pty_master, data)
        if self._client is not None:
            try:
                self._client.sendall(data)
            except OSError:
                self._drop_client()

    def _flush(self) -> None:
        now = time.monotonic()
        with self._lock:
            due = [d for t, d in self._out if t <= now]
            self._out = [(t, d) for t, d in self._out if t > now]
        for data in due:
            self._write(data)

    def _send(self, reply: Reply, version: int | None = None) -> None:
        data = reply.encode(self.protocol if version is None else version)
        if self.faults.drop_tx and self._rng.random() < self.faults.drop_tx:
            return
        if self.faults.corrupt_tx and self._rng.random() < self.faults.corrupt_tx:
            data = self._flip_bit(data)
        with self._lock:
            self._out.append((time.monotonic() + self.faults.delay_s, data))

    # ----- protocol ------------------------------------------------------------------
    def feed(self, data: bytes) -> None:
        """Bytes from the host; the e-stop byte acts at once, lines are queued."""
        with self._lock:
            for b in data:
                byte = bytes([b])
                if byte == ESTOP_BYTE:
                    if self.faults.ignore_estop_bytes > 0:
                        self.faults.ignore_estop_bytes -= 1  # lost on the line
                        continue
                    self.emergency_stop()
                    continue
                self._rx += byte
                if byte == b"\n":
                    line, self._rx = self._rx, b""
                    if self.faults.drop_rx and self._rng.random() < self.faults.drop_rx:
                        i = int(self._rng.integers(0, len(line) - 1))
                        line = line[:i] + line[i + 1:]
                    if self.faults.corrupt_rx and self._rng.random() < self.faults.corrupt_rx:
                        line = self._flip_bit(line)
                    self._handle_line(line)

    def _flip_bit(self, line: bytes) -> bytes:
        """One bit of one byte (not the newline) flipped: what line noise does."""
        i = int(self._rng.integers(0, len(line) - 1))
        flipped = line[i] ^ (1 << int(self._rng.integers(0, 7)))
        if flipped in (ord("\n"), ord("!")):
            flipped = line[i] ^ 0x40
        return line[:i] + bytes([flipped]) + line[i + 1:]

    def _handle_line(self, line: bytes) -> None:
        if not line.strip():
            return
        try:
            cmd = parse_command(unframe(line, self.protocol))
        except FrameError:
            try:  # a HELLO always comes in version 1's framing (a host that restarted)
                cmd = parse_command(unframe(line, 1))
                if cmd.name != "HELLO":
                    raise FrameError("only HELLO in version 1 framing")
            except FrameError:
                self._send(Reply("rs", self._last_seq + 1))
                return
        if cmd.name == "HELLO":
            asked = int(cmd.args[0]) if cmd.args and cmd.args[0].isdigit() else 1
            chosen = max(1, min(asked, self.max_protocol))
            self._send(Reply("ok", cmd.seq, (
                f"trussalign-sim protocol={chosen} next={self._last_seq + 1} "
                f"arms={','.join(self.arms.labels)} projectors={','.join(self.projectors)}")), version=1)
            self.protocol = chosen  # from the next line on, both ways
            return
        if cmd.seq in self._replies:  # seen before: never execute twice, repeat the answer
            self._send(self._replies[cmd.seq])
            if self._outcomes.get(cmd.seq) == "done":
                self._send(Reply("done", cmd.seq))
            return
        if cmd.seq == 0:
            self._reply(Reply("err", 0, f"{ERR_FORMAT} sequence number 0 is for HELLO only"))
            return
        self._last_seq = max(self._last_seq, cmd.seq)
        handler = {
            "STATUS": self._status, "QUERY": self._query, "MOVE": self._move, "PROJ": self._proj,
            "STOP": self._stop_cmd, "RESET": self._reset,
        }.get(cmd.name)
        if handler is None:
            self._reply(Reply("err", cmd.seq, f"{ERR_UNKNOWN} unknown command {cmd.name}"))
            return
        handler(cmd)

    def _reply(self, reply: Reply) -> None:
        """Send and remember the answer to a sequence number (for duplicates)."""
        self._replies[reply.seq] = reply
        if reply.kind == "err":
            self._outcomes.setdefault(reply.seq, "refused")
        self._send(reply)
        if len(self._replies) > 10000:
            for seq in sorted(self._replies)[:5000]:
                self._replies.pop(seq, None)
                self._outcomes.pop(seq, None)

    def _status(self, cmd) -> None:
        poses = " ".join(f"{lab}={format_pose(self.arms.pose(lab).rotvec_deg, self.arms.pose(lab).t)}"
                         for lab in self.arms.labels)
        proj = ",".join(f"{k}:{int(v)}" for k, v in self.projectors.items())
        self._send(Reply("ok", cmd.seq, (
            f"state={self.state} done={self._last_done} queue={len(self._queue)} alarm={self.alarm} "
            f"{poses} proj={proj}")))

    def _query(self, cmd) -> None:
        if len(cmd.args) != 1 or not cmd.args[0].isdigit():
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} QUERY takes one sequence number"))
            return
        q = int(cmd.args[0])
        self._send(Reply("ok", cmd.seq, f"seq={q} state={self._outcomes.get(q, 'unknown')}"))

    def _move(self, cmd) -> None:
        if self.state == "alarm":
            self._reply(Reply("err", cmd.seq, f"{ERR_ALARM} alarm {self.alarm}: send RESET"))
            return
        if len(cmd.args) != 7 or cmd.args[0] not in self.arms.labels:
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} MOVE takes an arm ({','.join(self.arms.labels)}) and 6 numbers"))
            return
        try:
            v = [float(x) for x in cmd.args[1:]]
        except ValueError:
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} MOVE: not a number in {' '.join(cmd.args[1:])}"))
            return
        if not all(math.isfinite(x) for x in v):
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} MOVE: numbers must be finite"))
            return
        delta = Transform.from_rotvec_deg(v[:3], v[3:])
        angle, dist = float(np.linalg.norm(v[:3])), float(np.linalg.norm(v[3:]))
        lim = self.limits
        if angle > lim.max_step_deg or dist > lim.max_step_mm:
            self._reply(Reply("err", cmd.seq, (
                f"{ERR_STEP} step {angle:.2f} deg {dist:.2f} mm exceeds {lim.max_step_deg} deg {lim.max_step_mm} mm")))
            return
        arm = cmd.args[0]
        # Check the pose after every move already accepted for this arm.
        pose = self.arms.pose(arm)
        if self._current is not None and self._current.arm == arm:
            pose = self._current.commanded @ self._current.start_pose
        for m in self._queue:
            if m.arm == arm:
                pose = m.commanded @ pose
        target = delta @ pose
        home = self.arms.home[arm]
        if np.abs(target.t - home.t).max() > lim.workspace_mm or \
                angle_between_deg(target.R[:, 0], home.R[:, 0]) > lim.max_tilt_deg:
            self._reply(Reply("err", cmd.seq, f"{ERR_WORKSPACE} move would leave the workspace of arm {arm}"))
            return
        self._outcomes[cmd.seq] = "queued"
        self._queue.append(Motion(cmd.seq, arm, delta))
        self._reply(Reply("ok", cmd.seq))

    def _proj(self, cmd) -> None:
        if len(cmd.args) != 2 or cmd.args[0] not in self.projectors or cmd.args[1] not in ("0", "1"):
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} PROJ takes a projector ({','.join(self.projectors)}) and 0 or 1"))
            return
        self.projectors[cmd.args[0]] = cmd.args[1] == "1"
        self.arms.version += 1
        self._outcomes[cmd.seq] = "done"
        self._reply(Reply("ok", cmd.seq))

    def _stop_cmd(self, cmd) -> None:
        self._halt("stopped")
        self._outcomes[cmd.seq] = "done"
        self._reply(Reply("ok", cmd.seq))

    def _reset(self, cmd) -> None:
        self.state = "moving" if self._current else "idle"
        self.alarm = "-"
        self._outcomes[cmd.seq] = "done"
        self._reply(Reply("ok", cmd.seq))

    def emergency_stop(self) -> None:
        """Halt everything at once and enter the alarm state (the ``!`` byte)."""
        with self._lock:
            self._halt("emergency stop")
            self.state = "alarm"
            self.alarm = "estop"
            self._send(Reply("alarm", None, "estop"))

    def raise_alarm(self, reason: str = "fault") -> None:
        """Fault injection: the controller alarms by itself (e.g. a limit switch)."""
        with self._lock:
            self._halt(f"alarm {reason}")
            self.state, self.alarm = "alarm", reason
            self._send(Reply("alarm", None, reason))

    def _halt(self, why: str) -> None:
        halted = ([self._current] if self._current else []) + list(self._queue)
        if self._current is not None:
            self.executed.append(ExecutedMotion(self._current.seq, self._current.arm, completed=False))
        self._current = None
        self._queue.clear()
        for m in halted:
            self._outcomes[m.seq] = "cancelled"
            self._send(Reply("err", m.seq, f"{ERR_HALTED} {why}"))
        if self.state != "alarm":
            self.state = "idle"

    # ----- motion ----------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Advance the motion in progress; start the next queued one."""
        with self._lock:
            m = self._current
            if m is None and self._queue and self.state != "alarm":
                m = self._queue.popleft()
                self._begin(m, now)
            if m is None:
                return
            s = 1.0 if m.duration_s <= 0 else min(1.0, (now - m.started_s) / m.duration_s)
            self.arms.set_pose(m.arm, _interpolate(m.actual, s) @ m.start_pose @ _interpolate(m.jitter, s))
            if self.faults.disconnect_mid_move and s >= 0.5 and self._client is not None:
                self.faults.disconnect_mid_move = False
                self._drop_client()
            if s >= 1.0:
                self._current = None
                self._outcomes[m.seq] = "done"
                self._last_done = m.seq
                self.executed.append(ExecutedMotion(m.seq, m.arm, completed=True))
                self.state = "idle" if not self._queue else "moving"
                if self.faults.lose_next_done:
                    self.faults.lose_next_done = False
                else:
                    self._send(Reply("done", m.seq))

    def _begin(self, m: Motion, now: float) -> None:
        rotvec = m.commanded.rotvec_deg
        angle = float(np.linalg.norm(rotvec))
        e = self.actuation_error
        # Each move is off by a few per cent, plus a little absolute noise.
        rot_scale = 1 + e * self._rng.standard_normal()
        trans_scale = 1 + e * self._rng.standard_normal()
        m.actual = Transform(rotation_from_rotvec_deg(rotvec * rot_scale), m.commanded.t * trans_scale)
        # Repeatability: a little noise at the gripper, in the beam's own frame.
        m.jitter = Transform.from_rotvec_deg(self.noise_deg * self._rng.standard_normal(3),
                                             self.noise_mm * self._rng.standard_normal(3))
        m.start_pose = self.arms.pose(m.arm)
        m.started_s = now
        m.duration_s = max(float(np.linalg.norm(m.commanded.t)) / self.speed_mm_s, angle / self.speed_deg_s, 0.05)
        if self.faults.stick_next_move:
            self.faults.stick_next_move = False
            m.duration_s = math.inf
        self._current = m
        self._outcomes[m.seq] = "moving"
        self.state = "moving"


def _interpolate(delta: Transform, s: float) -> Transform:
    """The fraction ``s`` of a rigid delta (rotation angle and translation scaled)."""
    if s >= 1.0:
        return delta
    return Transform(rotation_from_rotvec_deg(delta.rotvec_deg * s), delta.t * s)
