"""A controller that restarts mid-move (its ``ok`` lost or not), on the real link over a
pseudo-terminal, under the real approval loop: no motion is ever run twice, and every
restart ends in fault with its reason. The truth is the simulated controller's motion log.

Frames come from the simulated arms' true poses (no rendering: the loop, the link and the
controller are what is under test here)."""

from __future__ import annotations

import json
import threading
import time
from collections import Counter

import numpy as np
import pytest

from app.audit import AuditLog
from app.config import LoopConfig, LoopSettings
from app.frames import MeasuredFrame
from app.loop import ApprovalLoop, State
from app.refusals import Conflict
from hardware.controllers import Controllers
from hardware.link import ControllerLink
from hardware.sim import DEFAULT_T_CAM_BASE, start_sim_station
from vision.geometry import Axis, Transform
from vision.planner import misalignment


class Feeder:
    """Frames of the simulated beams as they truly are, ten a second... in a thread."""

    def __init__(self, loop: ApprovalLoop, sim):
        self.loop, self.sim = loop, sim
        self._stop = threading.Event()
        self._id = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.wait(0.03):
            axes = {b.label: Axis(b.label, np.array([b.centre_mm - 150 * b.direction, b.centre_mm + 150 * b.direction]),
                                  b.direction, 0.002, 0.005) for b in self.sim.arms.beams_cam()}
            self._id += 1
            self.loop.on_frame(MeasuredFrame(self._id, time.time(), axes, {}, misalignment(axes["L"], axes["K"])))

    def close(self):
        self._stop.set()
        self._thread.join()


@pytest.fixture
def rig(tmp_path):
    log = tmp_path / "motions.jsonl"
    sim = start_sim_station(seed=3, speed_mm_s=200.0, speed_deg_s=50.0, motion_log=str(log), name="restart-test")
    # A lost ok costs the link its reply timeout: short, on a pty in this process.
    controllers = Controllers([(ControllerLink(sim.url, reply_timeout_s=0.1), ())])
    controllers.connect()
    audit = AuditLog(tmp_path / "audit.sqlite3")
    loop = ApprovalLoop(controllers, dict(DEFAULT_T_CAM_BASE), LoopSettings(loop=LoopConfig(stable_frames=3)), audit)
    feeder = Feeder(loop, sim)
    yield sim, controllers, loop, audit, log
    feeder.close()
    controllers.close()
    audit.close()
    sim.close()


def _shove(sim, rng):
    """A person puts beam L somewhere else near its home: a few degrees, a few mm."""
    home = sim.arms.home["L"]
    d = Transform.from_rotvec_deg(rng.uniform(-2, 2, 3), rng.uniform(-6, 6, 3))
    sim.arms.set_pose("L", Transform(d.R @ home.R, home.t + d.t))


def _release(loop):
    # Taken once the move thread has wound down (until then a Conflict says so).
    assert loop.wait_for(lambda l: l._worker is None or not l._worker.is_alive(), 10)
    loop.release("op")


def _approve_next(loop) -> str:
    """Approve the next proposal; one made before the arm was read back after a shove is
    refused at approval (the arm is not where it found it), and the next one approved."""
    for _ in range(3):
        assert loop.wait_for(lambda l: l.current_proposal() is not None, 20), (loop.state, loop.reason)
        try:
            return loop.approve(loop.current_proposal().id, "op")
        except Conflict as exc:
            assert "not where the proposal found it" in str(exc) or "stale" in str(exc) or \
                "no longer current" in str(exc), exc
    raise AssertionError("no proposal could be approved")


@pytest.mark.slow
def test_thirty_approved_moves_across_restarts_none_run_twice(rig):
    sim, controllers, loop, audit, log = rig
    ctl = sim.controller
    rng = np.random.default_rng(11)
    restarts_armed = faults_seen = 0
    for i in range(30):
        _shove(sim, rng)
        loop.invalidate("the beam was moved by hand")
        restart = i % 3 != 2
        ctl.faults.restart_mid_move = restart
        ctl.faults.lose_next_ok = i % 3 != 1
        restarts_armed += restart
        move_id = _approve_next(loop)
        assert loop.wait_for(lambda l: l.moves[move_id].state not in ("queued", "executing"), 30)
        record = loop.moves[move_id]
        if restart:
            assert loop.wait_for(lambda l: l.state == State.FAULT, 10), (loop.state, loop.reason)
            assert record.state == "failed" and "restarted" in loop.reason and "not sent again" in loop.reason
            assert "moves affected: N" in loop.reason  # the moves named
            faults_seen += 1
            _release(loop)
        else:
            assert record.state == "done", record.reason  # a lost ok alone is recovered by QUERY
        assert not ctl.faults.restart_mid_move and not ctl.faults.lose_next_ok
    assert ctl.restarts == restarts_armed == faults_seen == 20
    events = [json.loads(line) for line in log.read_text().splitlines()]
    starts = Counter(e["seq"] for e in events if e["event"] == "start")
    # Every sequence number the host sent started at most once, across every boot.
    assert starts and max(starts.values()) == 1, starts.most_common(3)
    halted = [e for e in events if e["event"] == "halt"]
    # Each restart comes at half the motion or, on a busy machine whose controller thread was
    # late, at its end before its done was said (fraction 1): either way only by the restart.
    assert len(halted) == 20 and all(e["why"] == "restart" and 0.45 <= e["fraction"] <= 1 for e in halted)
    assert len({e["boot"] for e in events}) == 21  # the first boot and one per restart
    # The audit log's commands and the motions the controller started agree one to one.
    commands = audit.events(kind="command", limit=1000)
    assert len(commands) == sum(starts.values())


def test_a_restart_while_idle_is_noticed_and_faults(rig):
    sim, controllers, loop, audit, log = rig
    sim.controller.restart()
    # The port came back: the link shakes hands at once and sees the new boot id.
    deadline = time.monotonic() + 10
    while controllers.restart is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert controllers.restart and "moves affected: none in progress" in controllers.restart
    # The station's watchdog would fault it; here the approval's move is refused, never sent.
    move_id = _approve_next(loop)
    assert loop.wait_for(lambda l: l.state == State.FAULT, 10)
    assert loop.moves[move_id].state == "failed" and "not sent" in loop.moves[move_id].reason
    assert not log.exists() or all(e["event"] != "start" for e in map(json.loads, log.read_text().splitlines()))
