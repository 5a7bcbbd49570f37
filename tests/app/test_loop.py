"""The approval loop on the simulated station (real pty, real frames, real SQLite)."""

import threading
import time

import numpy as np
import pytest

from app.config import LoopSettings, StationConfig
from app.loop import RELEASE_HOLDOFF_S, State
from app.refusals import Conflict, Locked, NotFound, Refused
from app.station import Station
from tests.app.conftest import wait_until
from hardware.protocol import ERR_STEP
from hardware.sim.controller import FirmwareLimits
from vision.geometry import Transform


def _config(**sim):
    return StationConfig.model_validate({
        "sim": {"seed": 5, "speed_mm_s": 100.0, "speed_deg_s": 25.0, **sim},
        "loop": {"stable_frames": 4}})


@pytest.fixture
def station(tmp_path):
    st = Station(_config(), tmp_path / "data").start()
    yield st
    st.stop()


def _proposal(st, timeout=20.0):
    assert st.loop.wait_for(lambda l: l.current_proposal() is not None, timeout), (st.loop.state, st.loop.reason)
    return st.loop.current_proposal()


def _completed(st):
    return [m.seq for m in st.sim.controller.executed if m.completed]


def test_concurrent_approvals_execute_once(station):
    p = _proposal(station)
    results, errors = [], []
    barrier = threading.Barrier(8)

    def approve():
        barrier.wait()
        try:
            results.append(station.loop.approve(p.id, "op"))
        except Refused as exc:
            errors.append(type(exc).__name__)

    threads = [threading.Thread(target=approve) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 1 and errors == ["Conflict"] * 7
    move_id = results[0]
    assert station.loop.wait_for(lambda l: l.moves[move_id].state == "done", 30)
    assert len(_completed(station)) == len(p.plan.steps)
    with pytest.raises(Refused) as err:
        station.loop.approve(p.id, "op")
    assert isinstance(err.value, Conflict)
    approvals = station.audit.events(kind="approval", proposal_id=p.id)
    assert len(approvals) == 1 and approvals[0]["who"] == "op"


def test_result_is_verified_against_the_prediction(station):
    p = _proposal(station)
    before = p.before
    move_id = station.loop.approve(p.id, "op")
    assert station.loop.wait_for(lambda l: l.moves[move_id].result is not None, 30)
    result = station.loop.moves[move_id].result
    assert result["measured"]["angle_deg"] < 0.1 * before["angle_deg"] + 0.05
    assert result["measured"]["offset_mm"] < 0.1 * before["offset_mm"] + 0.2
    assert not result["surprise"]
    kinds = [e["kind"] for e in reversed(station.audit.events(proposal_id=p.id))]
    assert kinds[:2] == ["proposal", "approval"] and kinds[-1] == "result"
    assert kinds.count("command") == kinds.count("ack") == kinds.count("outcome") == len(p.plan.steps)


def test_a_proposal_goes_stale_when_the_beams_move(station):
    p = _proposal(station)
    arms = station.sim.arms
    pose = arms.pose("L")
    arms.set_pose("L", Transform(pose.R, pose.t + np.array([0.0, 3.0, 0.0])))  # someone bumps the beam
    assert station.loop.wait_for(lambda l: l.proposal is None or l.proposal.id != p.id or l.proposal.stale, 10)
    with pytest.raises(Refused) as err:
        station.loop.approve(p.id, "op")
    assert isinstance(err.value, Conflict)
    assert _completed(station) == []
    newer = _proposal(station)
    assert newer.id != p.id


def test_estop_during_a_move(station):
    station.sim.controller.speed_mm_s = 5.0
    station.sim.controller.speed_deg_s = 1.0
    p = _proposal(station)
    move_id = station.loop.approve(p.id, "op")
    assert station.loop.wait_for(lambda l: l.state == State.EXECUTING, 10)
    time.sleep(0.3)
    station.loop.estop("op")
    assert station.loop.state == State.ESTOPPED
    assert station.loop.wait_for(lambda l: l.moves[move_id].state == "cancelled", 10)
    time.sleep(0.3)
    still = {lab: station.sim.arms.pose(lab).t.copy() for lab in ("L", "K")}
    time.sleep(0.5)
    assert all(np.allclose(station.sim.arms.pose(lab).t, still[lab]) for lab in still)
    assert station.sim.controller.state == "alarm"
    assert _completed(station) == []
    with pytest.raises(Refused) as err:
        station.loop.approve(p.id, "op")
    assert isinstance(err.value, Locked)
    time.sleep(RELEASE_HOLDOFF_S)
    station.loop.release("op")
    assert station.loop.state == State.MEASURING and station.sim.controller.state == "idle"
    assert _proposal(station).id != p.id


def test_a_lost_done_does_not_stop_the_loop(station):
    station.sim.controller.faults.lose_next_done = True
    p = _proposal(station)
    move_id = station.loop.approve(p.id, "op")
    assert station.loop.wait_for(lambda l: l.moves[move_id].state in ("done", "failed"), 30)
    assert station.loop.moves[move_id].state == "done"
    assert len(_completed(station)) == len(p.plan.steps)


def test_a_refused_move_stops_the_loop_with_the_reason(station):
    station.sim.controller.limits = FirmwareLimits(max_step_mm=0.5, max_step_deg=0.1)
    p = _proposal(station)
    move_id = station.loop.approve(p.id, "op")
    assert station.loop.wait_for(lambda l: l.state == State.FAULT, 10)
    assert "refused" in station.loop.reason and ERR_STEP in station.loop.reason
    assert station.loop.moves[move_id].state == "failed"
    assert _completed(station) == []
    station.sim.controller.limits = FirmwareLimits()
    station.loop.release("op")
    assert station.loop.state == State.MEASURING


def test_auto_mode_reaches_coaxial_and_stops(station):
    station.loop.set_auto(True, "op")
    assert station.loop.wait_for(lambda l: l.state == State.ALIGNED, 60), (station.loop.state, station.loop.reason)
    assert not station.loop.auto
    assert all(e["who"] == "auto" for e in station.audit.events(kind="approval"))
    last = station.loop.history[-1]["measured"]
    assert last["angle_deg"] < 0.05 and last["offset_mm"] < 0.1


def test_audit_log_survives_a_restart(tmp_path):
    data = tmp_path / "data"
    first = Station(_config(), data).start()
    try:
        p = _proposal(first)
        first.loop.reject(p.id, "op")
    finally:
        first.stop()
    second = Station(_config(), data).start()
    try:
        events = second.audit.events(limit=1000)
        assert any(e["kind"] == "rejection" and e["proposal_id"] == p.id and e["who"] == "op" for e in events)
        with pytest.raises(Refused) as err:
            second.loop.approve(p.id, "op")  # known, but not current
        assert isinstance(err.value, Conflict)
        with pytest.raises(Refused) as err:
            second.loop.approve("nosuchid", "op")
        assert isinstance(err.value, NotFound)
    finally:
        second.stop()


def test_projectors_follow_the_config(tmp_path):
    cfg = StationConfig.model_validate({"projectors": {"enabled": ["L1", "L2", "K1"]}, "loop": {"stable_frames": 4}})
    st = Station(cfg, tmp_path / "data").start()
    try:
        assert st.sim.controller.projectors == {"L1": True, "L2": True, "K1": True, "K2": False}
        measured = st.frames.fresh(time.monotonic()).measurement  # a frame captured with the projectors set
        k = measured.beam("K")
        assert not k.found and "K2" in k.reason  # no stripe without its projector
        assert measured.beam("L").found
    finally:
        st.stop()


def test_a_restart_latches_the_controllers_estop_and_flags_an_interrupted_move(tmp_path):
    # What a host killed mid-move leaves: a command and its ack in the audit log, no outcome;
    # the controller (which outlives the host) halted the motion when the heartbeat stopped,
    # then someone e-stopped it.
    from app.audit import AuditLog
    from app.loop import ApprovalLoop
    from app.station import reconcile
    from hardware.controllers import Controllers
    from hardware.link import ControllerLink
    from hardware.sim.arms import SimArms
    from hardware.sim.controller import SimController

    arms = SimArms({"L": Transform.identity()}, {"L": Transform.identity()}, radius_mm=25, length_mm=380)
    ctl = SimController(arms, speed_mm_s=5.0, projectors=())
    first = ControllerLink(ctl.start_pty(), reply_timeout_s=0.3)
    first.connect()
    audit = AuditLog(tmp_path / "audit.sqlite3")
    move = first.move("L", [0, 0, 0], [30.0, 0, 0])
    for m in ("m1", "m2"):
        audit.record("command", proposal_id="p1", move_id=m, step=0, arm="L", rotvec_deg=[0, 0, 0],
                     translation_mm=[30.0, 0, 0], boot=first.boot if m == "m1" else "0badb007")
        audit.record("ack", proposal_id="p1", move_id=m, step=0, seq=move.seq, state="accepted", reason="")
    first.close()  # the host dies here; the motion goes on, until the heartbeat's dead-man halts it
    wait_until(lambda: ctl.alarm == "heartbeat", what="the controller's dead-man to halt the motion")
    try:
        second = Controllers([(ControllerLink(first.url, reply_timeout_s=0.3), ())])
        second.connect()
        loop = ApprovalLoop(second, {}, LoopSettings(), audit)
        reconcile(second, audit, loop)
        assert ctl.alarm == "heartbeat" and not ctl.executed[0].completed  # the dead-man held
        assert loop.state == State.FAULT and "interrupted" in loop.reason and "cancelled" in loop.reason
        flagged = {e["move_id"]: e["detail"]["controller_state"] for e in audit.events(kind="interrupted")}
        # m2 was sent to a controller that has restarted since: what it says now is no answer.
        assert flagged["m1"] == "cancelled" and flagged["m2"].startswith("unknown: the controller restarted")
        assert audit.unfinished_commands() == []  # flagged once, not at every start
        ctl.emergency_stop()
        loop2 = ApprovalLoop(second, {}, LoopSettings(), audit)
        reconcile(second, audit, loop2)
        assert loop2.state == State.ESTOPPED and "e-stopped" in loop2.reason
        second.close()
    finally:
        audit.close()
        ctl.close()
