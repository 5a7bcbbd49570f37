"""A Universal Robots e-Series arm as one arm's controller (``ur://HOST``), through RTDE
with ``ur_rtde`` (``pip install -e '.[ur]'``).

The robot's TCP is the beam's middle (set it so in the robot's installation: the station
reads ``getActualTCPPose`` as the beam's pose in the robot's base frame, which is the arm's
base frame of the station). Each move becomes an absolute ``moveL`` target: the delta the
planner asks for applied to the actual TCP pose, after checking that the robot is where
the proposal found it (``FROM``, as protocol v3's ``MOVETO``) and that the target is within
its safety limits (``isPoseWithinSafetyLimits``). A protective stop or an emergency stop of
the robot is the station's alarm; the station's e-stop is ``triggerProtectiveStop`` and
``stopL``; a connection lost mid-move is an unknown outcome and a fault, never a resend.

Units: ur_rtde speaks metres and radians (a pose is ``[x, y, z, rx, ry, rz]``); the station
speaks the protocol's position ``[rx, ry, rz, tx, ty, tz]`` in degrees and mm.
"""

from __future__ import annotations

import itertools
import math
import threading
import time

import numpy as np

from hardware.line import LinkError
from hardware.motion import Move, MoveState
from vision.positioner import ArmModel

# getSafetyMode(): what the robot's safety system says, and what the station makes of it.
SAFETY_NORMAL, SAFETY_REDUCED = 1, 2
SAFETY_ALARMS = {3: "protective stop", 4: "recovery", 5: "safeguard stop", 6: "emergency stop (system)",
                 7: "emergency stop (robot)", 8: "safety violation", 9: "safety fault"}
POLL_S = 0.02


def position_of(tcp_pose) -> np.ndarray:
    """A UR TCP pose (m, rad) as the station's position (deg, mm)."""
    x = np.asarray(tcp_pose, dtype=float)
    return np.concatenate([np.degrees(x[3:]), x[:3] * 1000.0])


def tcp_pose_of(position) -> list[float]:
    """The station's position (deg, mm) as a UR TCP pose (m, rad)."""
    q = np.asarray(position, dtype=float)
    return [*(q[3:] / 1000.0), *np.radians(q[:3])]


class URController:
    """One UR arm behind the station's controller interface (``hardware.controllers``).

    Args:
        url: ``ur://HOST`` (the robot's address).
        arm: The station's label of the arm it holds.
        speed_mm_s, speed_deg_s: ``moveL``'s tool speed, and what durations are expected from.
        accel_mm_s2: ``moveL``'s tool acceleration.
        connect_rtde: ``(host) -> (control, receive, dashboard)``: how the ur_rtde interfaces
            are made (tests give fakes; by default the installed ``ur_rtde``).
    """

    def __init__(self, url: str, *, arm: str, speed_mm_s: float = 50.0, speed_deg_s: float = 10.0,
                 accel_mm_s2: float = 250.0, connect_rtde=None):
        self.url = url
        self.host = url.split("://", 1)[1].strip("/")
        self.arm = arm
        self.speed_mm_s, self.speed_deg_s, self.accel_mm_s2 = speed_mm_s, speed_deg_s, accel_mm_s2
        self._connect_rtde = connect_rtde or _ur_rtde
        self.models = {arm: ArmModel(arm, resolution=(0.01,) * 6, speed=(speed_deg_s,) * 3 + (speed_mm_s,) * 3,
                                     accel=(4 * speed_deg_s,) * 3 + (accel_mm_s2,) * 3)}
        self.homed = {arm: True}
        self.alarm: str | None = None
        self.estop_confirmed: bool | None = None
        self.restart: str | None = None  # a connection lost mid-move: why the station must fault
        self.unresponsive = ""  # RTDE's own connection checks say when the arm is gone (restart)
        self.last_error = ""
        self.reconnects = 0
        self.corrupt_lines = 0
        self._control = self._receive = self._dashboard = None
        self._seq = itertools.count(1)
        self._moves: dict[int, Move] = {}
        self._lock = threading.Lock()  # one RTDE command at a time (the e-stop does not take it)
        self._position = np.zeros(6)

    # ----- lifecycle -----------------------------------------------------------------
    def connect(self) -> dict:
        """Connect RTDE's control and receive interfaces and the dashboard.

        Raises:
            LinkError: ur_rtde not installed, or the robot does not answer.
        """
        try:
            self._control, self._receive, self._dashboard = self._connect_rtde(self.host)
        except ImportError:
            raise LinkError(f"{self.url}: ur_rtde is not installed: pip install -e '.[ur]'") from None
        except RuntimeError as exc:
            raise LinkError(f"{self.url}: the robot does not answer over RTDE: {exc}") from None
        self.read_status()
        return {"arms": self.arm}

    def close(self) -> None:
        for part in (self._control, self._receive, self._dashboard):
            if part is not None:
                try:
                    part.disconnect()
                except RuntimeError:
                    pass

    @property
    def arms(self) -> list[str]:
        return [self.arm]

    @property
    def projectors(self) -> list[str]:
        return []

    @property
    def connected(self) -> bool:
        return bool(self._control is not None and self._control.isConnected() and self._receive.isConnected())

    # ----- state ---------------------------------------------------------------------
    def _alarm_now(self) -> str | None:
        r = self._receive
        if r.isEmergencyStopped():
            return "estop"
        if r.isProtectiveStopped():
            return "protective stop"
        mode = r.getSafetyMode()
        return None if mode in (SAFETY_NORMAL, SAFETY_REDUCED) else SAFETY_ALARMS.get(mode, f"safety mode {mode}")

    def read_status(self) -> dict:
        """The robot's state in the station's terms (as a controller's ``STATUS``)."""
        if not self.connected:
            raise LinkError(f"{self.url}: not connected to the robot")
        self._position = position_of(self._receive.getActualTCPPose())
        self.alarm = self._alarm_now()
        if self.alarm in ("estop", "protective stop") and self.estop_confirmed is False:
            self.estop_confirmed = True
        steady = self._control.isSteady()
        state = "alarm" if self.alarm else "idle" if steady else "moving"
        rot, trans = tuple(self._position[:3]), tuple(self._position[3:])
        return {"state": state, "alarm": self.alarm, "queue": 0, "poses": {self.arm: (rot, trans)},
                "positions": {self.arm: self._position.copy()}, "homed": {self.arm: True}, "projectors": {}}

    def position(self, arm: str) -> np.ndarray:
        return self._position.copy()

    def query(self, seq: int) -> str | None:
        move = self._moves.get(seq)
        return None if move is None else move.state.value

    def describe(self) -> dict:
        return {"url": self.url, "kind": "ur", "protocol": None, "boot": None, "build": None,
                "connected": self.connected, "alarm": self.alarm, "estop_confirmed": self.estop_confirmed,
                "heartbeat_ms": 0, "reconnects": self.reconnects, "corrupt_lines": 0, "last_error": self.last_error,
                "restart": self.restart, "unresponsive": self.unresponsive,
                "arms": [{"arm": self.arm, "kind": "cartesian", "mechanism": "pose",
                          "axes": list(self.models[self.arm].axes), "homed": True,
                          "position": [round(float(v), 6) for v in self._position]}]}

    # ----- motion --------------------------------------------------------------------
    def move(self, arm: str, rotvec_deg, translation_mm, *, target=None, start=None,
             tol: tuple[float, float] = (0.03, 0.03)) -> Move:
        """One ``moveL`` to an absolute target; returns once started, refused or unknown.

        The target is ``target`` if given, else the delta applied to the actual pose; the
        robot must be within ``tol`` of ``start`` (if given) and the target within its
        safety limits, else nothing moves (``refused``).
        """
        move = Move(arm, tuple(float(v) for v in rotvec_deg), tuple(float(v) for v in translation_mm), kind="MOVETO")
        move.seq = next(self._seq)
        self._moves[move.seq] = move
        model = self.models[arm]
        with self._lock:
            try:
                self.read_status()
                if self.alarm:
                    move._set(MoveState.REFUSED, f"the robot is in {self.alarm}: clear it on the pendant, then release")
                    return move
                now = self._position
                if start is not None:
                    tols = np.array([tol[0] if u == "deg" else tol[1] for u in model.units])
                    off = np.abs(now - np.asarray(start, float))
                    if np.any(off > tols):
                        k = int(np.argmax(off / tols))
                        move._set(MoveState.REFUSED, f"arm {arm} not at FROM: {model.axes[k]} off by "
                                                     f"{off[k]:.3f} {model.units[k]}")
                        return move
                if target is None:
                    from vision.geometry import Transform

                    T = Transform.from_rotvec_deg(rotvec_deg, translation_mm) @ model.hand(now)
                    target = np.concatenate([T.rotvec_deg, T.t])
                move.target = tuple(float(v) for v in target)
                pose = tcp_pose_of(target)
                if not all(math.isfinite(v) for v in pose):
                    move._set(MoveState.REFUSED, "target not finite")
                    return move
                if not self._control.isPoseWithinSafetyLimits(pose):
                    move._set(MoveState.REFUSED, f"target outside the robot's safety limits: {np.round(pose, 5).tolist()}")
                    return move
                move.expected_s = model.duration_s(now, target)
                move._set(MoveState.SENT)
                if not self._control.moveL(pose, self.speed_mm_s / 1000.0, self.accel_mm_s2 / 1000.0, True):
                    move._set(MoveState.REFUSED, "the robot refused moveL")
                    return move
                move._set(MoveState.ACCEPTED)
            except RuntimeError as exc:  # ur_rtde raises RuntimeError when the link is gone
                self._lost(move, exc)
        return move

    def _lost(self, move: Move, exc: Exception) -> None:
        why = f"{self.url}: connection to the robot lost ({exc})"
        self.last_error = why
        if move.state in (MoveState.SENT, MoveState.ACCEPTED):
            move._set(MoveState.UNKNOWN, f"{why} during this move: not sent again; check the arm", settle=True)
            self.restart = f"{why}; move {move.seq} of arm {move.arm} unknown; re-measure before anything moves again"
        elif not move.state.final:
            move._set(MoveState.REFUSED, why)

    def wait(self, move: Move, timeout_s: float | None = None) -> MoveState:
        """Until the robot is at rest at the target (done), stopped (cancelled: e-stop,
        protective stop), or its outcome cannot be known (unknown: connection lost, or not
        at the target when at rest, or overdue)."""
        budget = timeout_s if timeout_s is not None else 3 * move.expected_s + 2.0
        deadline = time.monotonic() + budget
        started = time.monotonic()
        model = self.models[move.arm]
        while not move.state.final:
            try:
                alarm = self._alarm_now()
                connected = self.connected
            except RuntimeError as exc:
                self._lost(move, exc)
                break
            if not connected:
                self._lost(move, RuntimeError("RTDE disconnected"))
                break
            if alarm:
                self.alarm = alarm
                move._set(MoveState.CANCELLED, f"halted: the robot's {alarm}")
                break
            # Done once the async move has finished and the robot is at rest at the target.
            if time.monotonic() - started > 0.1 and self._control.getAsyncOperationProgress() < 0 \
                    and self._control.isSteady():
                self._position = position_of(self._receive.getActualTCPPose())
                off = np.abs(self._position - np.asarray(move.target))
                tols = np.array([0.05 if u == "deg" else 0.1 for u in model.units])
                if np.all(off <= tols):
                    move._set(MoveState.DONE)
                else:
                    move._set(MoveState.UNKNOWN, f"the robot came to rest {off.max():.3f} from its target")
                break
            if time.monotonic() > deadline:
                move._set(MoveState.UNKNOWN, f"motion not finished after {budget:.1f} s")
                break
            time.sleep(POLL_S)
        return move.state

    def home(self, arm: str) -> Move:
        move = Move(arm, (0.0,) * 3, (0.0,) * 3, kind="HOME")
        move._set(MoveState.DONE)  # a UR knows where it is
        return move

    def stop(self) -> None:
        try:
            self._control.stopL(10.0, False)
        except RuntimeError as exc:
            raise LinkError(f"{self.url}: stopL failed: {exc}") from None

    def estop(self) -> None:
        """The robot's own protective stop at once, then ``stopL``; confirmed when the robot
        reports the protective stop (``estop_confirmed``)."""
        self.estop_confirmed = False
        try:
            self._control.triggerProtectiveStop()
            self._control.stopL(10.0, True)
            if self._receive.isProtectiveStopped() or self._receive.isEmergencyStopped():
                self.estop_confirmed = True
        except (RuntimeError, AttributeError) as exc:
            raise LinkError(f"{self.url}: e-stop not sent to the robot: {exc}; use the robot's own e-stop") from None

    def reset(self) -> None:
        """Unlock a protective stop (the dashboard) and restart the RTDE control script."""
        try:
            if self._receive.isProtectiveStopped():
                self._dashboard.connect(2000)
                self._dashboard.closeSafetyPopup()
                self._dashboard.unlockProtectiveStop()
                self._control.reuploadScript()
        except RuntimeError as exc:
            raise LinkError(f"{self.url}: could not clear the protective stop: {exc}") from None
        self.alarm = self._alarm_now()

    def set_projector(self, name: str, on: bool) -> dict[str, int]:
        raise LinkError(f"{self.url}: a UR arm switches no projectors (projector {name})")

    def acknowledge_restart(self) -> None:
        self.restart = None


def _ur_rtde(host: str):
    """The installed ur_rtde's interfaces to the robot at ``host``."""
    import dashboard_client
    import rtde_control
    import rtde_receive

    return (rtde_control.RTDEControlInterface(host), rtde_receive.RTDEReceiveInterface(host),
            dashboard_client.DashboardClient(host))
