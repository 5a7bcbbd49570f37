"""The UR e-Series back end against a fake robot whose method names and signatures are
checked against the installed ur_rtde module (a renamed or re-shaped call fails here)."""

from __future__ import annotations

import inspect
import math
import re
import time

import numpy as np
import pytest

from hardware.motion import MoveState
from hardware.ur import URController, position_of, tcp_pose_of


class FakeRobot:
    """A UR arm: moveL interpolates the TCP pose at the tool speed given; faults on demand."""

    def __init__(self, pose_m_rad):
        self.pose = np.asarray(pose_m_rad, float)
        self.start = self.target = self.pose.copy()
        self.t0 = self.t1 = 0.0
        self.protective = False
        self.connected = True
        self.disconnect_at: float | None = None  # fraction of the next motion at which RTDE drops
        self.box_m = 0.5  # the safety limits: the TCP within this of the origin
        self.movel_calls: list[tuple] = []

    def now(self):
        if self.t1 > self.t0:
            s = min(1.0, (time.monotonic() - self.t0) / (self.t1 - self.t0))
            if self.disconnect_at is not None and s >= self.disconnect_at:
                self.connected, self.disconnect_at = False, None
            self.pose = self.start + s * (self.target - self.start)
            if s >= 1.0:
                self.t0 = self.t1 = 0.0
        return self.pose

    def halt(self):
        self.now()
        self.t0 = self.t1 = 0.0

    def check(self):
        if not self.connected:
            raise RuntimeError("RTDE connection lost")


class FakeControl:
    def __init__(self, robot: FakeRobot):
        self.r = robot

    def moveL(self, pose: list, speed: float = 0.25, acceleration: float = 1.2, asynchronous: bool = False) -> bool:
        self.r.check()
        self.r.movel_calls.append((list(pose), speed, acceleration, asynchronous))
        self.r.start, self.r.target = self.r.now().copy(), np.asarray(pose, float)
        dist = float(np.linalg.norm(self.r.target[:3] - self.r.start[:3]))
        self.r.t0 = time.monotonic()
        self.r.t1 = self.r.t0 + max(dist / speed, 0.05)
        return True

    def stopL(self, a: float = 10.0, asynchronous: bool = False) -> None:
        self.r.check()
        self.r.halt()

    def isPoseWithinSafetyLimits(self, arg0: list) -> bool:
        return bool(np.all(np.abs(np.asarray(arg0[:3])) <= self.r.box_m))

    def triggerProtectiveStop(self) -> bool:
        self.r.halt()
        self.r.protective = True
        return True

    def isConnected(self) -> bool:
        self.r.now()
        return self.r.connected

    def disconnect(self) -> None:
        pass

    def getAsyncOperationProgress(self) -> int:
        self.r.check()
        return 0 if self.r.t1 > self.r.t0 else -1

    def isSteady(self) -> bool:
        self.r.check()
        self.r.now()
        return self.r.t1 <= self.r.t0

    def reuploadScript(self) -> bool:
        return True


class FakeReceive:
    def __init__(self, robot: FakeRobot):
        self.r = robot

    def getActualTCPPose(self) -> list:
        self.r.check()
        return list(self.r.now())

    def isProtectiveStopped(self) -> bool:
        return self.r.protective

    def isEmergencyStopped(self) -> bool:
        return False

    def getSafetyMode(self) -> int:
        return 3 if self.r.protective else 1

    def isConnected(self) -> bool:
        self.r.now()
        return self.r.connected

    def disconnect(self) -> None:
        pass


class FakeDashboard:
    def __init__(self, robot: FakeRobot):
        self.r = robot

    def connect(self, timeout_ms: int = 2000) -> None:
        pass

    def closeSafetyPopup(self) -> None:
        pass

    def unlockProtectiveStop(self) -> None:
        self.r.protective = False

    def disconnect(self) -> None:
        pass


def _overloads(doc: str, name: str) -> list[list[str]]:
    """The parameter names (self left out) of each signature pybind11 wrote for ``name``."""
    out = []
    for m in re.finditer(rf"{name}\(self: [\w.]+(?:, )?(.*?)\) ->", doc):
        out.append([p.split(":")[0].strip() for p in m.group(1).split(", ") if p])
    return out


@pytest.mark.parametrize("fake, module, cls", [
    (FakeControl, "rtde_control", "RTDEControlInterface"),
    (FakeReceive, "rtde_receive", "RTDEReceiveInterface"),
    (FakeDashboard, "dashboard_client", "DashboardClient")])
def test_the_fakes_speak_the_installed_ur_rtde(fake, module, cls):
    mod = pytest.importorskip(module, reason="ur_rtde is not installed on this machine (pip install -e '.[ur]')")
    real = getattr(mod, cls)
    for name, method in inspect.getmembers(fake, inspect.isfunction):
        if name.startswith("_"):
            continue
        assert hasattr(real, name), f"{cls}.{name} is not in the installed ur_rtde"
        params = [p for p in inspect.signature(method).parameters if p != "self"]
        assert params in _overloads(getattr(real, name).__doc__, name), \
            f"{cls}.{name}{tuple(params)} matches none of {_overloads(getattr(real, name).__doc__, name)}"


# The TCP (the beam's middle) 0.3 m out along x, tool z down.
START = [0.3, -0.1, 0.2, math.pi, 0.0, 0.0]


@pytest.fixture
def ur():
    robot = FakeRobot(START)
    c = URController("ur://127.0.0.1", arm="L", speed_mm_s=200.0,
                     connect_rtde=lambda host: (FakeControl(robot), FakeReceive(robot), FakeDashboard(robot)))
    c.connect()
    yield c, robot
    c.close()


def test_units_round_trip():
    q = position_of(START)
    assert np.allclose(q, [180.0, 0, 0, 300.0, -100.0, 200.0])
    assert np.allclose(tcp_pose_of(q), START)


def test_a_delta_becomes_an_absolute_movel_from_the_actual_pose(ur):
    c, robot = ur
    start = c.position("L")
    move = c.move("L", [0, 0, 0], [20.0, -10.0, 5.0], start=start)
    assert move.state == MoveState.ACCEPTED
    assert c.wait(move) == MoveState.DONE
    (pose, speed, accel, asynchronous), = robot.movel_calls
    assert np.allclose(pose[:3], [0.32, -0.11, 0.205]) and np.allclose(pose[3:], START[3:])
    assert speed == pytest.approx(0.2) and asynchronous is True
    assert np.allclose(c.position("L")[3:], [320.0, -110.0, 205.0], atol=1e-6)


def test_a_target_outside_the_safety_limits_is_refused_before_anything_moves(ur):
    c, robot = ur
    move = c.move("L", [0, 0, 0], [400.0, 0, 0])
    assert move.state == MoveState.REFUSED and "safety limits" in move.reason
    assert robot.movel_calls == []


def test_a_robot_not_where_the_proposal_found_it_is_refused(ur):
    c, robot = ur
    stale = c.position("L") + np.array([0, 0, 0, 1.0, 0, 0])  # 1 mm off in x
    move = c.move("L", [0, 0, 0], [5.0, 0, 0], start=stale)
    assert move.state == MoveState.REFUSED and "not at FROM" in move.reason and robot.movel_calls == []


def test_a_protective_stop_mid_move_cancels_it_and_is_the_alarm(ur):
    c, robot = ur
    move = c.move("L", [0, 0, 0], [100.0, 0, 0])
    time.sleep(0.1)
    robot.protective = True
    robot.halt()
    assert c.wait(move) == MoveState.CANCELLED and "protective stop" in move.reason
    assert c.read_status()["state"] == "alarm"
    c.reset()
    assert c.read_status()["state"] == "idle"


def test_a_disconnect_mid_move_is_unknown_and_never_resent(ur):
    c, robot = ur
    robot.disconnect_at = 0.5
    move = c.move("L", [0, 0, 0], [100.0, 0, 0])
    assert c.wait(move) == MoveState.UNKNOWN and "not sent again" in move.reason
    assert c.restart and "unknown" in c.restart
    assert len(robot.movel_calls) == 1


def test_the_estop_is_the_robots_protective_stop_and_stopl(ur):
    c, robot = ur
    move = c.move("L", [0, 0, 0], [100.0, 0, 0])
    c.estop()
    assert robot.protective and c.estop_confirmed is True
    frozen = robot.now().copy()
    assert c.wait(move) == MoveState.CANCELLED
    time.sleep(0.05)
    assert np.allclose(robot.now(), frozen)  # nothing moves after the stop
