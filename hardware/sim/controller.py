"""The simulated controller: arms behind the protocol of PROTOCOL.md (versions 1 to 3).

It is reached through a pseudo-terminal and, optionally, a TCP port (``port.py``).
Motions take time and carry an actuation error; faults can be injected from tests and
from the command line, among them what real controllers do: a restart mid-move (a new
boot id, the outcome table, the queue and open-loop positions lost, the port gone and
back as a USB device re-enumerates), a lost ``ok``, a missed heartbeat.

Each arm is a cartesian arm (its position is the beam's pose, read back as a robot's
encoders give it: the actuation error shows in the readback) or a ``gonio4`` joint arm
(two tilts, two cross shifts on steppers: its position is the step count, exact, while
the mechanism carries the error; after a restart it must be homed).

``motion_log``: one JSON line per motion started, finished or halted, with the boot id and
the fraction made: the truth of what the arms did, for tests and for anyone checking.
"""

from __future__ import annotations

import json
import math
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from hardware.protocol import (DEFAULT_HEARTBEAT_MS, ERR_ALARM, ERR_ARGS, ERR_FORMAT, ERR_HALTED, ERR_NO_SESSION,
                               ERR_NOT_AT, ERR_NOT_HOMED, ERR_STEP, ERR_UNKNOWN, ERR_WORKSPACE, ESTOP_BYTE,
                               HEARTBEAT_BYTE, PROTOCOL_VERSION, FrameError, Reply, format_numbers, parse_command,
                               parse_numbers, parse_reply, sign, signed, unframe)
from hardware.sim.arms import SimArms
from hardware.sim.camera import Light
from hardware.sim.port import SimPort
from vision.geometry import Transform, angle_between_deg, rotation_from_rotvec_deg
from vision.positioner import ArmModel

BUILD_ID = "trussalign-sim-3"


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
        restart_mid_move: Halfway through the next motion the controller restarts: the
            motion stops where it is, the queue, the outcome table and the negotiated
            session are lost, open-loop arms lose their position, the boot id is new, and
            the port goes away and comes back (a USB device re-enumerating; with
            ``restart_keeps_port`` it stays, as behind a USB-serial chip, and only the
            controller's unasked ``boot`` line and its ``E10`` refusals tell).
        lose_next_ok: The ``ok`` of the next ``MOVE`` or ``MOVETO`` is lost (the motion runs).
        hang_at_s, hang_for_s: From ``hang_at_s`` seconds after the controller started, for
            ``hang_for_s``, it reads nothing (a hung board, a full USB buffer): the port stays
            open, nothing is answered, no heartbeat is heard (its dead-man halts a motion),
            and the host's writes block once the line's buffer is full.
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
    restart_mid_move: bool = False
    restart_keeps_port: bool = False
    lose_next_ok: bool = False
    hang_at_s: float | None = None
    hang_for_s: float = 1e9


@dataclass(frozen=True)
class FirmwareLimits:
    """What the controller refuses whatever the host sent."""

    max_step_deg: float = 10.0
    max_step_mm: float = 50.0
    workspace_mm: float = 150.0  # beam centre within this box half-size of its home
    max_tilt_deg: float = 30.0  # beam axis within this angle of its home direction


def joint_model(arm: str, centre_mm, *, speed_deg_s: float, speed_mm_s: float, tilt_deg: float = 10.0,
                shift_mm: float = 60.0) -> ArmModel:
    """The reference positioner (PROTOCOL.md's ``gonio4``): two goniometers about base z and
    y through ``centre_mm`` on a y-z stage, steppers at 0.001 deg and 0.001 mm per step,
    homed at each start."""
    return ArmModel(arm, "joint", "gonio4", ("a", "b", "y", "z"), ("deg", "deg", "mm", "mm"),
                    frozenset({"ry", "rz", "ty", "tz"}), (0.001, 0.001, 0.001, 0.001),
                    (-tilt_deg, -tilt_deg, -shift_mm, -shift_mm), (tilt_deg, tilt_deg, shift_mm, shift_mm),
                    (speed_deg_s, speed_deg_s, speed_mm_s, speed_mm_s),
                    (4 * speed_deg_s, 4 * speed_deg_s, 4 * speed_mm_s, 4 * speed_mm_s), 16, True,
                    tuple(float(c) for c in centre_mm))


@dataclass
class Motion:
    """One accepted move (``MOVE``, ``MOVETO`` or ``HOME``)."""

    seq: int
    arm: str
    commanded: Transform | None = None  # MOVE: the delta
    target: np.ndarray | None = None  # MOVETO: the position
    home: bool = False
    actual: Transform = None
    jitter: Transform = None
    start_pose: Transform = None
    q_from: np.ndarray | None = None  # a joint arm's counts at the start, and at the end
    q_to: np.ndarray | None = None
    q_phys_from: np.ndarray | None = None  # where its mechanism really is, and goes
    q_phys_to: np.ndarray | None = None
    started_s: float = 0.0
    duration_s: float = 0.0
    fraction: float = 0.0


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
                 max_protocol: int = PROTOCOL_VERSION, serves: tuple[str, ...] | None = None,
                 arm_kind: str = "cartesian", motion_log: str = "", name: str = "trussalign-sim"):
        self.arms = arms
        self.limits = limits
        self.speed_mm_s = speed_mm_s
        self.speed_deg_s = speed_deg_s
        self.actuation_error = actuation_error
        self.noise_mm = noise_mm
        self.noise_deg = noise_deg
        self.faults = Faults()
        self.projectors = {name: True for name in projectors}
        self.light: Light | None = None  # the projectors' physical light, when a camera sees it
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
        self.started = time.monotonic()
        self.port = SimPort(self.feed, self._idle, reading=self.reading)
        self.labels = list(serves) if serves is not None else list(arms.labels)
        self.name = name
        self.arm_kind = arm_kind
        self.models = {lab: self._model(lab) for lab in self.labels}
        # A joint arm's step counts (its position as the controller knows it); its mechanism's
        # real axis values, which carry the actuation error; the beam's pose at q = 0.
        self._counts = {lab: np.zeros(4) for lab in self.labels if arm_kind == "joint"}
        self._q_phys = {lab: np.zeros(4) for lab in self.labels if arm_kind == "joint"}
        self._T_home = {lab: arms.pose(lab) for lab in self.labels}
        self.homed = {lab: not self.models[lab].homing for lab in self.labels}
        self.motion_log = motion_log
        self.boot = secrets.token_hex(4)
        self.restarts = 0
        self.session = True  # False from a restart until the next HELLO (protocol 3)
        self.heartbeat_s = 0.0
        self._last_heard = time.monotonic()
        self._boot_t = time.monotonic()
        self._exposures_before = 0
        self._trigger: tuple[float, float] | None = None  # (since, period_s) of the camera trigger

    def _model(self, arm: str) -> ArmModel:
        if self.arm_kind == "joint":
            return joint_model(arm, self.arms.pose(arm).t, speed_deg_s=self.speed_deg_s, speed_mm_s=self.speed_mm_s)
        # A cartesian arm reports its translations' box about its home (the firmware also
        # keeps the beam's axis within max_tilt_deg of its home direction).
        t = self.arms.home[arm].t
        w = self.limits.workspace_mm
        return ArmModel(arm, speed=(self.speed_deg_s,) * 3 + (self.speed_mm_s,) * 3,
                        lower=(-math.inf,) * 3 + tuple(t - w), upper=(math.inf,) * 3 + tuple(t + w), queue=64)

    def position(self, arm: str) -> np.ndarray:
        """The arm's position as the controller reads it (a cartesian arm's encoders: the
        beam's pose; a joint arm's step counts)."""
        if self.arm_kind == "joint":
            m = self._current
            if m is not None and m.arm == arm and m.q_to is not None and not m.home:
                res = np.asarray(self.models[arm].resolution)  # the steps made so far
                return np.round((m.q_from + m.fraction * (m.q_to - m.q_from)) / res) * res
            return self._counts[arm].copy()
        T = self.arms.pose(arm)
        return np.concatenate([T.rotvec_deg, T.t])

    # ----- the line ----------------------------------------------------------------
    def start_pty(self) -> str:
        """Open a pseudo-terminal pair and return the path the host should open."""
        return self.port.start_pty()

    def start_tcp(self, port: int = 0, host: str = "127.0.0.1") -> int:
        """Listen on a TCP port (``socket://host:port``); returns the port."""
        return self.port.start_tcp(port, host)

    @property
    def pty_path(self) -> str | None:
        return self.port.pty_path

    def close(self) -> None:
        self.port.close()

    def reading(self) -> bool:
        """Whether the controller reads its line now (not hung: ``Faults.hang_at_s``)."""
        at = self.faults.hang_at_s
        return at is None or not (at <= time.monotonic() - self.started < at + self.faults.hang_for_s)

    def _idle(self) -> None:
        self.tick(time.monotonic())
        self._flush()

    def _flush(self) -> None:
        now = time.monotonic()
        with self._lock:
            due = [d for t, d in self._out if t <= now]
            self._out = [(t, d) for t, d in self._out if t > now]
        for data in due:
            self.port.write(data)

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
                if byte == HEARTBEAT_BYTE:
                    self._last_heard = time.monotonic()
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
                if not self.session:
                    cmd = self._any_framing(line)
                    if cmd is not None:
                        self._send(Reply("err", cmd.seq, f"{ERR_NO_SESSION} no session boot={self.boot}"), version=1)
                        return
                self._send(Reply("rs", self._last_seq + 1))
                return
        self._last_heard = time.monotonic()
        if cmd.name == "HELLO":
            body, valid = signed(cmd.body)
            if valid is False:  # a signed HELLO that does not match its signature: resend
                self._send(Reply("rs", 0))
                return
            cmd = parse_command(body)
            asked = int(cmd.args[0]) if cmd.args and cmd.args[0].isdigit() else 1
            chosen = max(1, min(asked, self.max_protocol))
            extra = ""
            if chosen >= 3:
                asked_hb = [a.split("=", 1)[1] for a in cmd.args[1:] if a.startswith("heartbeat_ms=")]
                hb = int(asked_hb[0]) if asked_hb and asked_hb[0].isdigit() else DEFAULT_HEARTBEAT_MS
                self.heartbeat_s = hb / 1000.0
                extra = f" boot={self.boot} build={BUILD_ID} heartbeat_ms={hb}"
            else:
                self.heartbeat_s = 0.0
            answer = Reply("ok", cmd.seq, (f"{self.name} protocol={chosen} next={self._last_seq + 1} "
                                           f"arms={','.join(self.labels)} projectors={','.join(self.projectors)}{extra}"))
            if chosen >= 3:
                answer = parse_reply(sign(f"ok N{cmd.seq} {answer.text}"))
            self._send(answer, version=1)
            self.protocol = chosen  # from the next line on, both ways
            self.session = True
            return
        if not self.session:
            self._send(Reply("err", cmd.seq, f"{ERR_NO_SESSION} no session boot={self.boot}"), version=1)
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
        if self.protocol >= 3:
            handler = handler or {"MOVETO": self._moveto, "CAPS": self._caps, "HOME": self._home,
                                  "TRIG": self._trig}.get(cmd.name)
        if handler is not None and cmd.name in ("MOVE", "MOVETO", "HOME") and self.state == "alarm":
            self._reply(Reply("err", cmd.seq, f"{ERR_ALARM} alarm {self.alarm}: send RESET"))
            return
        if handler is None:
            self._reply(Reply("err", cmd.seq, f"{ERR_UNKNOWN} unknown command {cmd.name}"))
            return
        handler(cmd)

    def _any_framing(self, line: bytes):
        for version in (3, 2, 1):
            try:
                return parse_command(unframe(line, version))
            except FrameError:
                continue
        return None

    def _reply(self, reply: Reply, lose: bool = False) -> None:
        """Send and remember the answer to a sequence number (for duplicates)."""
        self._replies[reply.seq] = reply
        if reply.kind == "err":
            self._outcomes.setdefault(reply.seq, "refused")
        if not lose:
            self._send(reply)
        if len(self._replies) > 10000:
            for seq in sorted(self._replies)[:5000]:
                self._replies.pop(seq, None)
                self._outcomes.pop(seq, None)

    def _status(self, cmd) -> None:
        poses = " ".join(f"{lab}={format_numbers(self.position(lab))}" for lab in self.labels)
        proj = ",".join(f"{k}:{int(v)}" for k, v in self.projectors.items())
        extra = ""
        if self.protocol >= 3:
            extra = (f" boot={self.boot} homed={','.join(f'{a}:{int(h)}' for a, h in self.homed.items())}"
                     f" exposures={self.exposures}")
        self._send(Reply("ok", cmd.seq, (
            f"state={self.state} done={self._last_done} queue={len(self._queue)} alarm={self.alarm} "
            f"{poses} proj={proj}{extra}")))

    def _query(self, cmd) -> None:
        if len(cmd.args) != 1 or not cmd.args[0].isdigit():
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} QUERY takes one sequence number"))
            return
        q = int(cmd.args[0])
        extra = f" boot={self.boot}" if self.protocol >= 3 else ""
        self._send(Reply("ok", cmd.seq, f"seq={q} state={self._outcomes.get(q, 'unknown')}{extra}"))

    @property
    def exposures(self) -> int:
        """The camera trigger output's pulses so far."""
        if self._trigger is None:
            return self._exposures_before
        since, period = self._trigger
        return self._exposures_before + int((time.monotonic() - since) / period)

    def pulses(self) -> tuple[float, float, int] | None:
        """The trigger output as a camera wired to it sees it: ``(since, period_s,
        count_before)`` (monotonic time it started, its period, the pulses before), or None."""
        with self._lock:
            return None if self._trigger is None else (*self._trigger, self._exposures_before)

    def _trig(self, cmd) -> None:
        if len(cmd.args) != 1 or not cmd.args[0].isdigit() or int(cmd.args[0]) > 60000:
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} TRIG takes a period in ms (0: off)"))
            return
        self._exposures_before = self.exposures
        period_ms = int(cmd.args[0])
        self._trigger = (time.monotonic(), period_ms / 1000.0) if period_ms else None
        self._outcomes[cmd.seq] = "done"
        self._reply(Reply("ok", cmd.seq))

    def _caps(self, cmd) -> None:
        if len(cmd.args) != 1 or cmd.args[0] not in self.labels:
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} CAPS takes an arm ({','.join(self.labels)})"))
            return
        arm = cmd.args[0]
        self._send(Reply("ok", cmd.seq, self.models[arm].to_caps(self.homed[arm])))

    def _home(self, cmd) -> None:
        if len(cmd.args) != 1 or cmd.args[0] not in self.labels:
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} HOME takes an arm ({','.join(self.labels)})"))
            return
        self._outcomes[cmd.seq] = "queued"
        self._queue.append(Motion(cmd.seq, cmd.args[0], home=True))
        self._reply(Reply("ok", cmd.seq))

    def _planned(self, arm: str) -> np.ndarray:
        """The arm's position after every motion already accepted for it."""
        q = self.position(arm)
        for m in ([self._current] if self._current else []) + list(self._queue):
            if m.arm != arm:
                continue
            if m.home:
                q = np.zeros_like(q) if self.arm_kind == "joint" else q
            elif m.target is not None:
                q = m.target
            elif self.arm_kind != "joint":
                T = m.commanded @ self.models[arm].hand(q)
                q = np.concatenate([T.rotvec_deg, T.t])
        return q

    def _moveto(self, cmd) -> None:
        a = cmd.args
        if len(a) != 7 or a[0] not in self.labels or a[2] != "FROM" or a[4] != "TOL":
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} MOVETO takes an arm ({','.join(self.labels)}), "
                                              "a position, FROM, a position, TOL and two numbers"))
            return
        arm = a[0]
        model = self.models[arm]
        try:
            target = np.array(parse_numbers(a[1], len(model.axes)))
            start = np.array(parse_numbers(a[3], len(model.axes)))
            tol_deg, tol_mm = (float(x) for x in a[5:7])
            if not (math.isfinite(tol_deg) and math.isfinite(tol_mm) and tol_deg >= 0 and tol_mm >= 0):
                raise ValueError("TOL must be two finite numbers of zero or more")
        except ValueError as exc:
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} MOVETO: {exc}"))
            return
        if not self.homed[arm]:
            self._reply(Reply("err", cmd.seq, f"{ERR_NOT_HOMED} arm {arm} not homed: send HOME {arm}"))
            return
        tol = np.array([tol_deg if u == "deg" else tol_mm for u in model.units])
        now = self._planned(arm)
        if np.all(np.abs(now - target) <= tol):  # there already: a repeat does nothing
            self._outcomes[cmd.seq] = "done"
            self._reply(Reply("ok", cmd.seq))
            self._send(Reply("done", cmd.seq))
            return
        if np.any(np.abs(now - start) > tol):
            self._reply(Reply("err", cmd.seq, f"{ERR_NOT_AT} arm {arm} not at FROM: at {format_numbers(now)}"))
            return
        beyond = model.outside(target)
        if beyond:
            self._reply(Reply("err", cmd.seq, f"{ERR_WORKSPACE} beyond the soft limits of arm {arm}: {'; '.join(beyond)}"))
            return
        D = model.motion(now, target)
        if self._refuse_step(cmd.seq, arm, D):
            return
        self._outcomes[cmd.seq] = "queued"
        self._queue.append(Motion(cmd.seq, arm, target=target))
        self._reply(Reply("ok", cmd.seq), lose=self._take_lose_ok())

    def _take_lose_ok(self) -> bool:
        if self.faults.lose_next_ok:
            self.faults.lose_next_ok = False
            return True
        return False

    def _refuse_step(self, seq: int, arm: str, delta: Transform) -> bool:
        """The firmware's own checks of a step, whatever the host sent: its size, and the
        beam's place after it (box about its home, tilt from its home direction)."""
        angle, dist = float(np.linalg.norm(delta.rotvec_deg)), float(np.linalg.norm(delta.t))
        lim = self.limits
        if angle > lim.max_step_deg or dist > lim.max_step_mm:
            self._reply(Reply("err", seq, (
                f"{ERR_STEP} step {angle:.2f} deg {dist:.2f} mm exceeds {lim.max_step_deg} deg {lim.max_step_mm} mm")))
            return True
        if self.arm_kind == "joint":
            return False  # its soft limits bound it
        pose = self.arms.pose(arm)
        if self._current is not None and self._current.arm == arm:
            pose = self._end_pose(self._current, pose)
        for m in self._queue:
            if m.arm == arm:
                pose = self._end_pose(m, pose)
        target = delta @ pose
        home = self.arms.home[arm]
        if np.abs(target.t - home.t).max() > lim.workspace_mm or \
                angle_between_deg(target.R[:, 0], home.R[:, 0]) > lim.max_tilt_deg:
            self._reply(Reply("err", seq, f"{ERR_WORKSPACE} move would leave the workspace of arm {arm}"))
            return True
        return False

    def _end_pose(self, m: Motion, pose: Transform) -> Transform:
        if m.target is not None:
            return self.models[m.arm].hand(m.target)
        return pose if m.home else m.commanded @ pose

    def _move(self, cmd) -> None:
        if len(cmd.args) != 7 or cmd.args[0] not in self.labels:
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} MOVE takes an arm ({','.join(self.labels)}) and 6 numbers"))
            return
        if self.arm_kind == "joint":
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} MOVE: arm {cmd.args[0]} is a joint arm; send MOVETO"))
            return
        if not self.homed[cmd.args[0]]:
            self._reply(Reply("err", cmd.seq, f"{ERR_NOT_HOMED} arm {cmd.args[0]} not homed: send HOME {cmd.args[0]}"))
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
        arm = cmd.args[0]
        if self._refuse_step(cmd.seq, arm, delta):
            return
        self._outcomes[cmd.seq] = "queued"
        self._queue.append(Motion(cmd.seq, arm, delta))
        self._reply(Reply("ok", cmd.seq), lose=self._take_lose_ok())

    def _proj(self, cmd) -> None:
        if len(cmd.args) != 2 or cmd.args[0] not in self.projectors or cmd.args[1] not in ("0", "1"):
            self._reply(Reply("err", cmd.seq, f"{ERR_ARGS} PROJ takes a projector ({','.join(self.projectors)}) and 0 or 1"))
            return
        self.projectors[cmd.args[0]] = cmd.args[1] == "1"
        if self.light is not None:
            self.light.switch(cmd.args[0], cmd.args[1] == "1")
        self._outcomes[cmd.seq] = "done"
        at = f"exposures={self.exposures} t_us={int((time.monotonic() - self._boot_t) * 1e6)}" \
            if self.protocol >= 3 else ""
        self._reply(Reply("ok", cmd.seq, at))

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
            self._log(self._current, "halt", why=why)
            self._count_halted(self._current)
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
            if m is not None and self.heartbeat_s > 0 and now - self._last_heard > self.heartbeat_s:
                # The dead-man: a host silent this long while an arm moves is frozen or cut off.
                self._halt("heartbeat missed")
                self.state, self.alarm = "alarm", "heartbeat"
                self._send(Reply("alarm", None, "heartbeat"))
                return
            if m is None and self._queue and self.state != "alarm":
                m = self._queue.popleft()
                self._begin(m, now)
                self._last_heard = max(self._last_heard, now)
            if m is None:
                return
            s = 1.0 if m.duration_s <= 0 else min(1.0, (now - m.started_s) / m.duration_s)
            m.fraction = s
            self._place(m, s)
            if self.faults.disconnect_mid_move and s >= 0.5 and self.port.has_client:
                self.faults.disconnect_mid_move = False
                self.port.drop_client()
            if self.faults.restart_mid_move and s >= 0.5:
                self.faults.restart_mid_move = False
                self.restart()
                return
            if s >= 1.0:
                self._current = None
                self._outcomes[m.seq] = "done"
                self._last_done = m.seq
                self.executed.append(ExecutedMotion(m.seq, m.arm, completed=True))
                self._log(m, "finish")
                if m.home:
                    self.homed[m.arm] = True
                if m.q_to is not None:
                    self._counts[m.arm] = m.q_to.copy()
                self.state = "idle" if not self._queue else "moving"
                if self.faults.lose_next_done:
                    self.faults.lose_next_done = False
                else:
                    self._send(Reply("done", m.seq))

    def _count_halted(self, m: Motion) -> None:
        """A joint arm's counts where its halted motion stopped: the steps made so far."""
        if m.q_to is not None and not m.home:
            self._counts[m.arm] = self.position(m.arm)

    def _place(self, m: Motion, s: float) -> None:
        """The arm's beam at fraction ``s`` of motion ``m``."""
        if m.q_phys_from is not None:
            q = m.q_phys_from + s * (m.q_phys_to - m.q_phys_from)
            self._q_phys[m.arm] = q
            self.arms.set_pose(m.arm, self.models[m.arm].hand(q) @ self._T_home[m.arm] @ _interpolate(m.jitter, s))
        else:
            self.arms.set_pose(m.arm, _interpolate(m.actual, s) @ m.start_pose @ _interpolate(m.jitter, s))

    def restart(self) -> None:
        """The controller restarts (watchdog, brown-out): the motion stops where it is; the
        queue, the outcome table, the session and a joint arm's step counts are lost; the
        boot id is new; the port goes away and comes back (unless ``restart_keeps_port``),
        and the first line is ``boot``."""
        with self._lock:
            if self._current is not None:
                self.executed.append(ExecutedMotion(self._current.seq, self._current.arm, completed=False))
                self._log(self._current, "halt", why="restart")
            self._current = None
            self._queue.clear()
            self._outcomes.clear()
            self._replies.clear()
            self._out.clear()
            self._last_seq = self._last_done = 0
            self.state, self.alarm = "idle", "-"
            self.boot = secrets.token_hex(4)
            self.restarts += 1
            self._trigger, self._exposures_before = None, 0
            self.session = self.max_protocol < 3
            self.protocol = 1
            self.heartbeat_s = 0.0
            self._boot_t = time.monotonic()
            for arm in self.labels:
                if self.models[arm].homing:
                    self.homed[arm] = False
                    self._counts[arm] = np.zeros(4)
            if not self.faults.restart_keeps_port:
                self.port.drop_client()
                if self.port.has_pty:
                    self.port.start_pty()
            if self.max_protocol >= 3:
                self._send(Reply("boot", None, f"{self.boot} build={BUILD_ID}"), version=1)

    def _log(self, m: Motion, event: str, **extra) -> None:
        if not self.motion_log:
            return
        rec = {"t": round(time.time(), 4), "boot": self.boot, "controller": self.name, "arm": m.arm, "seq": m.seq,
               "event": event, "kind": "home" if m.home else "moveto" if m.target is not None else "move",
               "fraction": round(m.fraction, 4), **extra}
        with open(self.motion_log, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def _begin(self, m: Motion, now: float) -> None:
        if self.arm_kind == "joint":
            self._begin_joint(m, now)
        else:
            self._begin_cartesian(m, now)
        self._current = m
        self._outcomes[m.seq] = "moving"
        self.state = "moving"
        self._log(m, "start")

    def _begin_joint(self, m: Motion, now: float) -> None:
        model = self.models[m.arm]
        m.q_from = self._counts[m.arm].copy()
        m.q_phys_from = self._q_phys[m.arm].copy()
        if m.home:  # to the switches: the mechanism's real zero, whatever the counts said
            m.q_to, m.q_phys_to = np.zeros(4), np.zeros(4)
            m.duration_s = model.duration_s(m.q_phys_from, m.q_phys_to)
        else:
            m.q_to = np.round(m.target / np.asarray(model.resolution)) * np.asarray(model.resolution)
            # Each axis off by a few per cent of its travel (screw pitch, gearing).
            scale = 1 + self.actuation_error * self._rng.standard_normal(4)
            m.q_phys_to = m.q_phys_from + (m.q_to - m.q_from) * scale
            m.duration_s = model.duration_s(m.q_from, m.q_to)
        m.jitter = Transform.from_rotvec_deg(self.noise_deg * self._rng.standard_normal(3),
                                             self.noise_mm * self._rng.standard_normal(3))
        m.started_s = now
        if self.faults.stick_next_move:
            self.faults.stick_next_move = False
            m.duration_s = math.inf

    def _begin_cartesian(self, m: Motion, now: float) -> None:
        if m.home:
            m.commanded = Transform.identity()
        elif m.target is not None:
            m.commanded = self.models[m.arm].hand(m.target) @ self.arms.pose(m.arm).inverse()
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


def _interpolate(delta: Transform, s: float) -> Transform:
    """The fraction ``s`` of a rigid delta (rotation angle and translation scaled)."""
    if s >= 1.0:
        return delta
    return Transform(rotation_from_rotvec_deg(delta.rotvec_deg * s), delta.t * s)
