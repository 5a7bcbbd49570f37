"""The approval loop alone: a fake controller link that moves two ideal axes, frames built
from those axes, and the loop's own clock. The truth is the fake world's geometry."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from app.audit import AuditLog
from app.config import AlignmentConfig, LoopConfig, LoopSettings
from app.frames import MeasuredFrame
from app.loop import ApprovalLoop, State
from app.refusals import Conflict, Locked, NotFound
from hardware.motion import Move, MoveState
from hardware.protocol import ERR_STEP
from vision.geometry import Axis, Transform, rotation_about, unit
from vision.planner import misalignment
from vision.positioner import free_model

T_CAM_BASE = {"L": Transform(rotation_about(np.array([1.0, 0, 0]), math.radians(90)), np.array([-500.0, 300, 500])),
              "K": Transform(rotation_about(np.array([0, 1.0, 0]), math.radians(180)), np.array([500.0, 300, 500]))}


class FakeLink:
    """Executes each move on the world's axes at once (or when ``gate`` opens); records it."""

    def __init__(self, world: dict[str, Axis]):
        self.world = world
        self.commands: list[tuple[str, np.ndarray, np.ndarray]] = []
        self.refuse = False
        self.gate: threading.Event | None = None
        self.estops = 0
        self.resets = 0
        self.stops = 0
        self.status_state = "idle"

    restart = None  # a controller restart seen (never, here)

    @property
    def models(self):
        return {arm: free_model(arm) for arm in self.world}

    def position(self, arm) -> np.ndarray:
        return np.zeros(6)  # a free model moves by the delta whatever the position

    def homed(self, arm) -> bool:
        return True

    def controller_of(self, arm):
        return self

    def acknowledge_restart(self) -> None:
        pass

    def move(self, arm, rotvec_deg, translation_mm, **_) -> Move:
        m = Move(arm, tuple(rotvec_deg), tuple(translation_mm))
        self.commands.append((arm, np.asarray(rotvec_deg, float), np.asarray(translation_mm, float)))
        m._set(MoveState.REFUSED, f"{ERR_STEP} step too large") if self.refuse else m._set(MoveState.ACCEPTED)
        return m

    def wait(self, move: Move, timeout_s=None) -> MoveState:
        if self.gate is not None:
            self.gate.wait(10)
            if self.estops:
                move._set(MoveState.CANCELLED, "halted")
                return move.state
        # The base-frame delta D moves the beam: T_cam_beam' = T_cb D T_cb^-1 T_cam_beam.
        D = Transform.from_rotvec_deg(move.rotvec_deg, move.translation_mm)
        C = T_CAM_BASE[move.arm] @ D @ T_CAM_BASE[move.arm].inverse()
        a = self.world[move.arm]
        self.world[move.arm] = Axis(a.label, C.apply(a.points_mm), C.R @ a.direction, a.direction_sigma_deg,
                                    a.position_sigma_mm)
        move._set(MoveState.DONE)
        return move.state

    def estop(self) -> None:
        self.estops += 1
        if self.gate is not None:
            self.gate.set()

    def reset(self) -> None:
        self.resets += 1

    def stop(self) -> None:
        self.stops += 1

    def read_status(self) -> dict:
        return {"state": self.status_state, "alarm": None, "positions": {arm: np.zeros(6) for arm in self.world}}


def _axis(label, centre, direction, sigma_deg=0.002, sigma_mm=0.005):
    d = unit(np.asarray(direction, float))
    c = np.asarray(centre, float)
    return Axis(label, np.array([c - 150 * d, c + 150 * d]), d, sigma_deg, sigma_mm)


def _bumped(world: dict[str, Axis], dy_mm: float = 3.0) -> dict[str, Axis]:
    """The world with beam L knocked sideways (far beyond the measurement's noise)."""
    a = world["L"]
    return {**world, "L": Axis("L", a.points_mm + [0, dy_mm, 0], a.direction, a.direction_sigma_deg,
                               a.position_sigma_mm)}


@pytest.fixture
def rig(tmp_path):
    world = {"L": _axis("L", [-250.0, 4.0, 520.0], [1.0, 0.03, -0.02]),
             "K": _axis("K", [250.0, 0.0, 520.0], [1.0, 0.0, 0.0])}
    link = FakeLink(world)
    now = [1000.0]
    audit = AuditLog(tmp_path / "audit.sqlite3")
    loop = ApprovalLoop(link, dict(T_CAM_BASE), LoopSettings(loop=LoopConfig(stable_frames=3)), audit,
                        clock=lambda: now[0])
    frame_id = [0]

    def feed(n=1, world_override=None):
        for _ in range(n):
            now[0] += 0.1
            frame_id[0] += 1
            axes = dict(world_override or link.world)
            loop.on_frame(MeasuredFrame(frame_id[0], now[0], axes, {}, misalignment(axes["L"], axes["K"])))

    def approve(proposal_id, world_override=None):
        """Approve as an operator does while the camera runs: frames keep coming."""
        stop = threading.Event()

        def frames():
            while not stop.wait(0.02):
                feed(1, world_override)

        feeder = threading.Thread(target=frames)
        feeder.start()
        try:
            return loop.approve(proposal_id, "op")
        finally:
            stop.set()
            feeder.join()

    yield loop, link, feed, approve
    audit.close()


def _wait_state(loop, *states):
    assert loop.wait_for(lambda l: l.state in states, 5.0), (loop.state, loop.reason)


def test_proposal_after_stable_frames_executes_its_base_moves_once(rig):
    loop, link, feed, approve = rig
    feed(2)
    assert loop.current_proposal() is None  # not yet stable_frames frames
    feed(1)
    p = loop.current_proposal()
    assert p is not None and all(s.beam == "L" for s in p.plan.steps)
    with pytest.raises(NotFound):
        loop.approve("nosuch", "op")
    approve(p.id)
    with pytest.raises(Conflict):
        loop.approve(p.id, "op")
    _wait_state(loop, State.VERIFYING)
    # What reached the controller is each step carried into arm L's base frame, independently.
    assert len(link.commands) == len(p.plan.steps)
    for step, (arm, rotvec, trans) in zip(p.plan.steps, link.commands):
        R, t = step.matrix()
        T = T_CAM_BASE[arm]
        D = Transform.from_rotvec_deg(rotvec, trans)
        C = T @ D @ T.inverse()
        assert arm == "L" and np.allclose(C.R, R, atol=1e-9) and np.allclose(C.t, t, atol=1e-6)
    mis = misalignment(link.world["L"], link.world["K"])
    assert mis["angle_deg"] < 1e-6 and mis["offset_mm"] < 1e-6  # ideal arms: coaxial
    record = next(iter(loop.moves.values())).to_json()
    # The moves at the arms' speeds: each axis of the position at its own (a free model:
    # 5 deg/s, 20 mm/s, no acceleration limit), the slowest.
    expected = sum(max(*(abs(m.q_to - m.q_from)[:3] / 5.0), *(abs(m.q_to - m.q_from)[3:] / 20.0), 0.05) for m in p.moves)
    assert record["started_at"] is not None and abs(record["duration_s"] - expected) < 0.01
    feed(3)
    _wait_state(loop, State.ALIGNED)
    assert loop.history[-1]["surprise"] is False


def test_frames_captured_before_the_motion_ended_are_not_verification(rig):
    loop, link, feed, approve = rig
    feed(3)
    p = loop.current_proposal()
    before = {k: v for k, v in link.world.items()}
    approve(p.id)
    _wait_state(loop, State.VERIFYING)
    mis = misalignment(before["L"], before["K"])
    loop.on_frame(MeasuredFrame(99, time.time(), before, {}, mis, captured=loop.clock() - 1.0))
    loop.on_frame(MeasuredFrame(100, time.time(), before, {}, mis, captured=loop.clock()))
    assert loop.state == State.VERIFYING and not loop.history


def test_a_bump_makes_the_proposal_stale(rig):
    loop, link, feed, approve = rig
    feed(3)
    p = loop.current_proposal()
    bumped = _bumped(link.world)
    feed(1, bumped)
    with pytest.raises(Conflict, match="stale"):
        loop.approve(p.id, "op")
    assert link.commands == []


def test_a_beam_that_jumps_with_no_move_commanded_is_flagged_and_not_acted_on(rig):
    """A distractor or a swapped stripe every other frame: the beam's axis jumps far beyond
    its sigma while nothing was commanded. The open proposal goes stale, none follows while
    it jumps, and the status says which beam, by how much, between which frames; once it
    holds still for a whole window, the flag goes and a proposal comes back."""
    loop, link, feed, approve = rig
    feed(3)
    assert loop.current_proposal() is not None and loop.unsteady == ""
    bumped = _bumped(link.world, dy_mm=20.0)
    for _ in range(4):  # true, swapped, true, swapped, ...
        feed(1, bumped)
        feed(1)
    assert loop.current_proposal() is None
    why = loop.status()["unsteady"]
    assert why.startswith("beam L moved 20.00 mm") and "no move commanded" in why, why
    assert link.commands == []
    feed(3)  # still again
    assert loop.status()["unsteady"] == "" and loop.current_proposal() is not None


def test_a_lost_beam_makes_the_proposal_stale(rig):
    loop, link, feed, approve = rig
    feed(3)
    p = loop.current_proposal()
    loop.on_frame(MeasuredFrame(50, time.time(), {"K": link.world["K"]}, {"L": "stripe of plane L2 not found"}))
    with pytest.raises(Conflict):
        loop.approve(p.id, "op")


def test_estop_mid_move_cancels_and_blocks_until_released(rig):
    loop, link, feed, approve = rig
    link.gate = threading.Event()
    feed(3)
    p = loop.current_proposal()
    move_id = approve(p.id)
    _wait_state(loop, State.EXECUTING)
    loop.estop("op")
    assert loop.state == State.ESTOPPED and link.estops == 1
    assert loop.wait_for(lambda l: l.moves[move_id].state == "cancelled", 5.0)
    feed(3)
    assert loop.current_proposal() is None
    with pytest.raises(Locked):
        loop.approve(p.id, "op")
    with pytest.raises(Conflict, match="release again"):
        loop.release("op")  # within the hold-off after the e-stop
    feed(6)
    loop.release("op")
    assert loop.state == State.MEASURING and link.resets == 1
    with pytest.raises(Conflict):
        loop.release("op")


def test_a_refused_move_is_a_fault_with_its_reason(rig):
    loop, link, feed, approve = rig
    link.refuse = True
    feed(3)
    approve(loop.current_proposal().id)
    _wait_state(loop, State.FAULT)
    assert "refused" in loop.reason and ERR_STEP in loop.reason


def test_an_arm_without_a_base_pose_cannot_be_approved(rig):
    loop, link, feed, approve = rig
    del loop.T_cam_base["L"]
    feed(3)
    p = loop.current_proposal()
    assert p is not None and "L" in loop.reason
    with pytest.raises(Conflict, match="base pose"):
        loop.approve(p.id, "op")
    assert link.commands == []


def test_a_settings_change_makes_the_proposal_stale(rig):
    loop, link, feed, approve = rig
    feed(3)
    p = loop.current_proposal()
    loop.apply_settings(LoopSettings(AlignmentConfig(angle_tol_deg=0.01), loop=LoopConfig(stable_frames=3)), ["alignment"])
    assert loop.settings.alignment.angle_tol_deg == 0.01
    with pytest.raises(Conflict):
        loop.approve(p.id, "op")


def test_auto_mode_stops_when_coaxial(rig):
    loop, link, feed, approve = rig
    loop.set_auto(True, "op")
    feed(3)
    assert loop.state == State.APPROVED
    feed(1)  # the first frame after the approval agrees: the move starts
    _wait_state(loop, State.VERIFYING)
    feed(3)
    _wait_state(loop, State.ALIGNED)
    assert not loop.auto and loop.auto_steps == 1


def test_an_approval_runs_only_if_the_present_agrees(rig):
    # A bump in the frame after the approval: nothing moves, 409, a new proposal follows.
    loop, link, feed, approve = rig
    feed(3)
    p = loop.current_proposal()
    bumped = _bumped(link.world)
    with pytest.raises(Conflict, match="moved"):
        approve(p.id, bumped)
    assert link.commands == [] and loop.state == State.MEASURING
    with pytest.raises(Conflict):
        loop.approve(p.id, "op")


def test_an_approval_without_a_fresh_frame_does_not_move(rig):
    loop, link, feed, approve = rig
    loop.settings.loop.max_frame_age_s = 0.2
    feed(3)
    with pytest.raises(Conflict, match="no frame after the approval"):
        loop.approve(loop.current_proposal().id, "op")
    assert link.commands == []


def test_the_watchdog_faults_on_old_frames_and_refuses_approval(rig):
    loop, link, feed, approve = rig
    feed(3)
    p = loop.current_proposal()
    now = loop.clock()
    loop.clock = lambda: now + loop.settings.loop.max_frame_age_s + 0.5  # the camera went quiet
    loop.check("camera unplugged")
    assert loop.state == State.FAULT and "no frame" in loop.reason and "camera unplugged" in loop.reason
    with pytest.raises(Conflict, match="fault"):
        loop.approve(p.id, "op")
    assert link.commands == []


def test_an_overdue_verification_is_a_fault(rig):
    loop, link, feed, approve = rig
    feed(3)
    approve(loop.current_proposal().id)
    _wait_state(loop, State.VERIFYING)
    t = loop.clock()
    loop.clock = lambda: t + loop.settings.loop.verify_timeout_s + 1
    loop._last_frame_at = loop.clock()  # frames come, but none verifies
    loop.check()
    assert loop.state == State.FAULT and "verification" in loop.reason


def test_an_e_stop_during_a_release_wins(rig):
    loop, link, feed, approve = rig
    loop.estop("op")
    link.status_state = "idle"

    def reset():  # the e-stop is pressed again while the RESET is on the line
        link.resets += 1
        loop.estop("op2")

    link.reset = reset
    feed(6)  # past the hold-off
    with pytest.raises(Conflict, match="emergency stop came"):
        loop.release("op")
    assert loop.state == State.ESTOPPED and link.estops == 3  # the later e-stop sent again after the RESET


def test_release_needs_the_controller_idle(rig):
    loop, link, feed, approve = rig
    loop.estop("op")
    feed(6)  # past the hold-off
    link.status_state = "moving"
    with pytest.raises(Conflict, match="moving"):
        loop.release("op")
    assert loop.state == State.ESTOPPED
    link.status_state = "idle"
    loop.release("op")
    assert loop.state == State.MEASURING


def test_a_move_of_unknown_outcome_is_sent_stop_and_faults(rig):
    loop, link, feed, approve = rig

    def lost(move, timeout_s=None):  # the done never comes and QUERY gets no answer
        move._set(MoveState.UNKNOWN, "motion not finished after 3.0 s: no answer")
        return move.state

    link.wait = lost
    feed(3)
    approve(loop.current_proposal().id)
    _wait_state(loop, State.FAULT)
    assert link.stops == 1 and "STOP sent" in loop.reason and "unknown" in loop.reason


def test_aligned_holds_on_noise_and_leaves_on_a_real_change(rig):
    loop, link, feed, approve = rig
    feed(3)
    approve(loop.current_proposal().id)
    _wait_state(loop, State.VERIFYING)
    feed(3)
    _wait_state(loop, State.ALIGNED)
    assert loop.averaged["tolerance"]["offset_mm"] == loop.settings.alignment.offset_tol_mm
    assert loop.averaged["misalignment"]["offset_mm"] < 1e-6

    offset_tol = loop.settings.alignment.offset_tol_mm

    def shifted(mm):  # beam L moved across its axis (the angle unchanged)
        return _bumped(link.world, mm)

    # Just over the offset tolerance, inside the margin (half the tolerance): ALIGNED holds.
    for _ in range(30):
        feed(1, shifted(1.2 * offset_tol))
    assert loop.state == State.ALIGNED
    assert offset_tol < loop.averaged["misalignment"]["offset_mm"] < 1.5 * offset_tol
    # A clear change: a proposal follows.
    feed(6, shifted(5 * offset_tol))
    assert loop.state == State.PROPOSED and loop.current_proposal() is not None


def test_a_fault_mid_move_halts_it_and_keeps_its_reason(rig):
    loop, link, feed, approve = rig
    link.gate = threading.Event()

    def stop():  # the controller halts the motion on STOP
        link.stops += 1
        link.estops += 1  # the gated wait then reports the move cancelled
        link.gate.set()

    link.stop = stop
    feed(3)
    move_id = approve(loop.current_proposal().id)
    _wait_state(loop, State.EXECUTING)
    loop.fault("no frame for 1.6 s: camera unplugged")
    assert loop.wait_for(lambda l: l.moves[move_id].state == "cancelled", 5.0)
    assert link.stops == 1 and loop.state == State.FAULT and loop.reason == "no frame for 1.6 s: camera unplugged"


def test_no_proposal_when_one_frame_is_more_uncertain_than_the_tolerances(rig):
    """Texture or dirt: each frame's axis sigma exceeds what the tolerances allow. Averaging
    frames of a still scene would shrink the scatter, not that bias; the loop says why and
    proposes nothing, until the measurement is good again."""
    loop, link, feed, approve = rig
    tol = loop.settings.alignment.angle_tol_deg
    uncertain = {lab: Axis(a.label, a.points_mm, a.direction, 2.5 * tol, a.position_sigma_mm)
                 for lab, a in link.world.items()}
    feed(5, uncertain)
    assert loop.state == State.MEASURING and loop.current_proposal() is None
    assert loop.reason.startswith("measurement too uncertain for the tolerances") and f"tolerances {tol:g} deg" in loop.reason
    assert link.commands == []
    feed(3)  # the same beams, measured well
    assert loop.state == State.PROPOSED and loop.current_proposal() is not None


def test_the_calibrations_own_sigma_counts_in_every_uncertainty(rig):
    """A calibration that leaves the misalignment uncertain by more than the tolerances can
    judge (its file's quality): the loop proposes nothing and says the calibration is why;
    a good one adds to the uncertainty of the proposal in quadrature."""
    loop, link, feed, approve = rig
    s = loop.settings
    s.calibration_sigma = {"angle_deg": 2.5 * s.alignment.angle_tol_deg, "offset_mm": 0.0}
    feed(5)
    assert loop.state == State.MEASURING and loop.current_proposal() is None
    assert "the calibration alone" in loop.reason and "calibrate again" in loop.reason
    s.calibration_sigma = {"angle_deg": 0.004, "offset_mm": 0.03}
    feed(5)
    p = loop.current_proposal()
    assert loop.state == State.PROPOSED and p is not None
    # One frame's sigma now at least the calibration's (the fake world's fits report theirs).
    assert p.frame_sigma["angle_deg"] >= 0.004 and p.frame_sigma["offset_mm"] >= 0.03


def _still(tmp_path):
    """A loop on a clock of its own (``now[0]``, monotonic) over a world that holds still,
    and ``frame(i, wall_offset_s)``: frame ``i`` captured now, stamped that far off the wall clock."""
    world = {"L": _axis("L", [-250.0, 4.0, 520.0], [1.0, 0.03, -0.02]),
             "K": _axis("K", [250.0, 0.0, 520.0], [1.0, 0.0, 0.0])}
    now = [500.0]
    loop = ApprovalLoop(FakeLink(world), dict(T_CAM_BASE), LoopSettings(), AuditLog(tmp_path / "audit.sqlite3"),
                        clock=lambda: now[0])

    def frame(i: int, wall_offset_s: float = 0.0) -> None:
        loop.on_frame(MeasuredFrame(i, time.time() + wall_offset_s, world, {}, misalignment(world["L"], world["K"]),
                                    captured=now[0]))
    return loop, now, frame


def test_the_first_frames_have_the_first_frames_time_then_the_watchdog_holds(tmp_path):
    """On a busy machine a camera, its renderer and the pipeline warm up: until the loop has
    had its first ``stable_frames`` frames (nothing can be proposed before) a frame may be
    as late as the first; after that, ``max_frame_age_s`` (and the camera's making time)."""
    from app.assess import FIRST_FRAME_S

    loop, now, frame = _still(tmp_path)
    stable = loop.settings.loop.stable_frames
    for i in range(stable - 1):
        frame(i)
        now[0] += FIRST_FRAME_S - 0.5  # each slow, none lost
        loop.check()
        assert loop.state != State.FAULT, loop.reason
    frame(stable)
    now[0] += loop.settings.loop.max_frame_age_s + 0.1
    loop.check()
    assert loop.state == State.FAULT and loop.reason.startswith("no frame for")


@pytest.mark.parametrize("wall_offset_s", [-3600.0, 3600.0])
def test_a_lost_camera_faults_whatever_the_wall_clock_says(tmp_path, wall_offset_s):
    # Frames stamped an hour off the wall clock (the clock set back or forward since):
    # ages are reckoned on the monotonic clock, so the camera's silence still faults.
    loop, now, frame = _still(tmp_path)
    for i in range(loop.settings.loop.stable_frames):  # past the warm-up
        frame(i, wall_offset_s)
    now[0] += loop.settings.loop.max_frame_age_s - 0.1
    loop.check()
    assert loop.state != State.FAULT
    now[0] += 0.2
    loop.check()
    assert loop.state == State.FAULT and loop.reason.startswith(f"no frame for {loop.settings.loop.max_frame_age_s + 0.1:.1f} s")


def test_a_calibration_capture_may_hold_the_camera_up_but_not_for_ever(tmp_path):
    # A capture (the station suspended: nothing moves) may keep the camera rendering or
    # exposing a new view past the frame watchdog's limit; a camera lost meanwhile still faults.
    from app.assess import SUSPENDED_FRAME_S

    loop, now, frame = _still(tmp_path)
    frame(1)
    with loop.suspended("calibration capture", "admin"):
        now[0] += 3 * loop.settings.loop.max_frame_age_s
        loop.check()
        assert loop.state == State.EXECUTING
        now[0] += SUSPENDED_FRAME_S
        loop.check()
        assert loop.state == State.FAULT and loop.reason.startswith("no frame for")
    assert loop.state == State.FAULT  # the suspension's end does not clear a fault


def test_after_a_capture_the_cameras_silence_is_reckoned_from_its_end(tmp_path):
    """A capture took the camera's frames for longer than the frame limit: its end is no
    lost camera, but the camera silent ``max_frame_age_s`` after it still is."""
    loop, now, frame = _still(tmp_path)
    for i in range(loop.settings.loop.stable_frames):  # past the warm-up
        frame(i)
    with loop.suspended("calibration capture", "admin"):
        now[0] += 4 * loop.settings.loop.max_frame_age_s
    loop.check()
    assert loop.state == State.MEASURING, loop.reason
    now[0] += loop.settings.loop.max_frame_age_s + 0.1
    loop.check()
    assert loop.state == State.FAULT and loop.reason.startswith("no frame for")
