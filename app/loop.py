"""The approval loop: measurements in, approved moves out, results checked.

A state machine, independent of HTTP::

    measuring -> proposed -> approved -> executing -> verifying -> proposed | aligned
    approved -> measuring (the first frame after the approval disagrees with the proposal)
    any state -> estopped (e-stop) ; any but estopped -> fault (a refused or unknown move,
        a frame too old, an overdue verification, a dead thread)
    estopped | fault -> measuring (release, by an operator, with the controller idle)

- A proposal is made from a measurement stable over ``stable_frames`` frames (averaged,
  with its uncertainty). It goes stale when the beams are seen to move or a different
  measurement arrives; approving a stale or an already approved proposal is refused.
- Approval executes the proposal's moves once, in order, through the controller link,
  once a frame captured after the approval still agrees with the proposal's measurement.
  Two approvals of one proposal, racing or not, give one execution.
- After the moves, the loop waits for frames captured after the last ``done``, compares
  the measured misalignment with the prediction, flags a result beyond the expected
  actuation error and the measurement's uncertainty, and proposes the next step.
- Auto mode approves by itself while results match predictions; it stops when coaxial,
  on a surprise, on the e-stop, on a fault, or after ``max_auto_steps``.
- Everything goes to the audit log.

Here: the state machine, its lock and the execution thread. What it decides is
``app/assess.py``'s, what it proposes ``app/proposals.py``'s, a step's way to the arms ``app/moves.py``'s.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from contextlib import contextmanager
from enum import Enum
from typing import Callable

import numpy as np

from app import assess
from app.assess import Assessment
from app.audit import AuditLog
from app.config import LoopSettings
from app.frames import MeasuredFrame
from app.moves import MoveRecord, send_step
from app.proposals import Proposal, drift, propose
from app.refusals import Conflict, Locked, NotFound
from hardware.controllers import Controllers
from hardware.line import LinkError
from hardware.motion import MoveState
from vision.geometry import Axis, Transform
from vision.planner import Plan, PlanError, coaxial, plan
from vision.positioner import LimitsError

log = logging.getLogger("trussalign")

RELEASE_HOLDOFF_S = 0.5  # no release this soon after an e-stop


class State(str, Enum):
    MEASURING = "measuring"
    PROPOSED = "proposed"
    APPROVED = "approved"
    EXECUTING = "executing"
    VERIFYING = "verifying"
    ALIGNED = "aligned"
    ESTOPPED = "estopped"
    FAULT = "fault"


IDLE = (State.MEASURING, State.PROPOSED, State.ALIGNED)  # measuring the beams, nothing moving or suspended


class ApprovalLoop:
    """See the module docstring.

    Args:
        controllers: The arms' controllers the moves go through.
        T_cam_base: Each arm's base pose in the camera frame (hand-eye); a plan that moves an
            arm without one is shown but cannot be approved.
        settings: Alignment, tolerance and loop settings.
        audit: The audit log.
        clock: Monotonic clock of every age, timeout and hold-off (frames' capture times,
            ``MeasuredFrame.captured``, are on it); a wall clock set back or forward
            changes none of them.
    """

    name = "loop"

    def __init__(self, controllers: Controllers, T_cam_base: dict[str, Transform],
                 settings: LoopSettings, audit: AuditLog, *, clock: Callable[[], float] = time.monotonic):
        self.controllers = controllers
        self.T_cam_base = T_cam_base
        self.settings = settings
        self.audit = audit
        self.clock = clock
        self.state = State.MEASURING
        self.reason = ""
        self.revision = 0  # changes with every change an operator sees (state, reason, auto, proposal)
        self.auto = False
        self.auto_steps = 0
        self.proposal: Proposal | None = None
        self.fraction = 1.0  # of the whole move the next proposals make (an operator's smaller step)
        self.moves: dict[str, MoveRecord] = {}
        self.history: list[dict] = []
        self.averaged: dict | None = None  # the misalignment the loop decides on, its sigma, the tolerance
        self._window: list[dict[str, Axis]] = []
        self._verify_after = 0.0
        self._started_at = clock()
        self._last_frame_at: float | None = None  # capture time of the newest frame
        self._last_made_s = 0.0  # how long the camera took to make it (``Frame.made_s``)
        self._frames_seen = 0  # since the start: the first ones may come slowly (a warm-up)
        self._resumed_at = -math.inf  # when a suspension (a calibration capture) last ended
        self.unsteady = ""  # a beam that jumped between frames with no move commanded, until it holds still
        self._last_id = -1  # the frame id of the last frame put in the window
        self._approved_at = 0.0
        self._suspended = False  # a calibration capture has the station (``suspended``)
        self._present: str | None = None  # after an approval: "" if a fresh frame agrees, else why not
        self._estops = 0
        self._last_estop_at = -math.inf
        self._executing: MoveRecord | None = None
        self._lock = threading.RLock()
        self._worker: threading.Thread | None = None
        self.changed = threading.Condition(self._lock)

    # ----- measurements ---------------------------------------------------------------
    def start(self) -> None:
        pass

    def stop(self) -> None:
        """Wait for a move being wound down (the station stops the arms before this)."""
        worker = self._worker
        if worker is not None and worker.is_alive():
            worker.join(timeout=5)
            if worker.is_alive():
                raise RuntimeError("the move thread did not end within 5 s")

    def on_frame(self, measured: MeasuredFrame) -> None:
        """Feed one measured frame."""
        with self._lock:
            now = self.clock()
            captured = min(measured.captured, now) if math.isfinite(measured.captured) else now
            self._frames_seen += 1
            if self._last_frame_at is None or captured > self._last_frame_at:
                self._last_frame_at = captured
                self._last_made_s = measured.frame.made_s if measured.frame is not None else 0.0
            axes = measured.axes
            lost = bool(measured.missing) or len(axes) != 2
            if self.state == State.APPROVED and self._present is None and captured > self._approved_at:
                # The approval holds only if the present still agrees with the proposal.
                self._present = "a beam is no longer seen" if lost else \
                    ("the beams moved since the proposal" if assess.moved(self._window, axes) else "")
                self.changed.notify_all()
                return
            if lost:
                self._window.clear()
                self._stale_if_proposed("a beam is no longer seen")
                return
            if self.state in (State.APPROVED, State.EXECUTING, State.ESTOPPED, State.FAULT):
                return
            if self.state == State.VERIFYING and captured <= self._verify_after:
                return  # captured before the last motion ended
            jumped = assess.moved(self._window, axes) if self._window else ""
            if jumped:
                self._window.clear()
                self._stale_if_proposed("the beams moved")
                if self.state in IDLE:
                    # No move commanded: a hand, a distractor, a stripe swapped between
                    # frames, or a beam knocked. Nothing is acted on until it holds still.
                    self.unsteady = (f"{jumped} between frames {self._last_id} and {measured.frame_id} with no move "
                                     "commanded (a hand, another object, a beam knocked?): nothing is proposed "
                                     "until the beams hold still")
                    self.revision += 1
            self._last_id = measured.frame_id
            self._window.append(axes)
            del self._window[:-self.settings.loop.stable_frames]
            if len(self._window) < self.settings.loop.stable_frames:
                return
            self.unsteady = ""  # a whole window holding still again
            m = assess.assess(self._window, self.settings.calibration_sigma)
            if self.state == State.VERIFYING:
                self._verify(measured.frame_id, m)
            elif self.state in (State.MEASURING, State.ALIGNED) or (
                    self.state == State.PROPOSED and self.proposal is not None and self.proposal.stale):
                self._propose(measured.frame_id, m)

    def _stale_if_proposed(self, why: str) -> None:
        if self.proposal is not None and not self.proposal.stale and self.state == State.PROPOSED:
            self.proposal.stale = True
            self.revision += 1
            self.audit.record("stale", proposal_id=self.proposal.id, reason=why)
            self.changed.notify_all()

    def _propose(self, frame_id: int, m: Assessment) -> None:
        s = self.settings
        tolerance = s.alignment.tolerance
        before, uncertainty = m.misalignment, m.uncertainty
        self.averaged = m.averaged(tolerance)
        why = assess.too_uncertain(m, tolerance, s.calibration_sigma)
        if why:
            if self.state == State.MEASURING and self.reason.startswith(assess.UNCERTAIN):
                self.reason = why  # the same refusal, this frame's figures
            else:
                self._stale_if_proposed("measurement too uncertain")
                self.proposal = None
                self._set_state(State.MEASURING, why)
            return
        if self.state == State.ALIGNED and assess.still_aligned(m, tolerance):
            return
        if coaxial(before, tolerance):
            if self.state != State.ALIGNED:
                self.audit.record("aligned", misalignment=before, uncertainty=uncertainty)
            self.proposal = None
            self._set_state(State.ALIGNED, "coaxial within tolerance")
            if self.auto:
                self._auto_off("auto mode stopped: coaxial")
            return
        try:
            a = s.alignment
            result = plan(m.axes, mode=a.mode, hold=a.hold, reference=s.reference,
                          target_mm=np.array(a.target_mm, dtype=float) if a.target_mm else None,
                          limits=s.limits.planner, fraction=self.fraction)
        except PlanError as exc:
            self.proposal = None
            self._set_state(State.FAULT, f"no plan: {exc}")
            self.audit.record("fault", reason=str(exc))
            return
        if self.proposal is not None and not self.proposal.stale:
            self.proposal.stale = True
        moving = sorted({step.beam for step in result.steps})
        try:
            proposal = propose(frame_id, m, result, self.T_cam_base, self.controllers.models,
                               {arm: self.controllers.position(arm) for arm in moving}, s.limits)
        except LimitsError as exc:
            self.proposal = None
            self._set_state(State.MEASURING, f"no proposal: {exc}")
            return
        unknown = [arm for arm in moving if arm not in self.T_cam_base]
        self.proposal = proposal
        not_homed = [arm for arm in moving if not self.controllers.homed(arm)]
        self._set_state(State.PROPOSED, f"base pose of arm {', '.join(unknown)} unknown: calibrate arms to approve"
                        if unknown else f"arm {', '.join(not_homed)} not homed: home it to approve" if not_homed
                        else "")
        self.audit.record("proposal", proposal_id=proposal.id, frame_id=frame_id, plan=proposal.to_json()["steps"],
                          measured=before, uncertainty=uncertainty)
        if self.auto:
            if self.auto_steps >= s.loop.max_auto_steps:
                self._auto_off(f"auto mode stopped after {self.auto_steps} steps")
            else:
                self._approve_locked(proposal.id, "auto")

    # ----- operator requests ------------------------------------------------------------
    def approve(self, proposal_id: str, who: str) -> str:
        """Approve a proposal; returns the id of the move that executes it.

        The moves start only when a frame captured after the approval still agrees with
        the measurement the proposal was made from (within its noise); this waits for it.

        Raises:
            Locked: while e-stopped.
            Conflict: stale, already approved, not current, an arm's base pose unknown, in
                fault, or the beams moved (or no frame came) since the proposal.
            NotFound: no such proposal was ever made.
        """
        with self._lock:
            move_id = self._approve_locked(proposal_id, who)
            record = self.moves[move_id]
            self.changed.wait_for(lambda: record.state != "queued", self.settings.loop.max_frame_age_s + 1.0)
            if record.state == "cancelled":
                raise Conflict(f"proposal {proposal_id} not executed: {record.reason}")
            return move_id

    def _approve_locked(self, proposal_id: str, who: str) -> str:
        if self.state == State.ESTOPPED:
            raise Locked("the emergency stop is engaged; release it first")
        if self.state == State.FAULT:
            raise Conflict(f"the station is in fault: {self.reason}; release it first")
        p = self.proposal
        if p is None or p.id != proposal_id:
            known = self.audit.events(kind="proposal", proposal_id=proposal_id, limit=1)
            if not known:
                raise NotFound(f"no proposal {proposal_id!r}")
            raise Conflict(f"proposal {proposal_id} is no longer current")
        if p.approved_by is not None:
            raise Conflict(f"proposal {proposal_id} was already approved by {p.approved_by}")
        if p.stale or self.state != State.PROPOSED:
            raise Conflict(f"proposal {proposal_id} is stale (the beams moved or a newer measurement came)")
        if len(p.moves) != len(p.plan.steps):
            raise Conflict(f"proposal {proposal_id} moves an arm whose base pose is unknown ({self.reason})")
        not_homed = sorted({m.arm for m in p.moves if not self.controllers.homed(m.arm)})
        if not_homed:
            raise Conflict(f"arm {', '.join(not_homed)} not homed: home it first")
        record = MoveRecord(uuid.uuid4().hex[:12], p.id, steps_total=len(p.plan.steps), duration_s=p.duration_s)
        # Recorded first: an approval the audit log cannot hold is not taken (AuditError).
        self.audit.record("approval", proposal_id=p.id, move_id=record.id, who=who, required=True)
        p.approved_by = who
        self.fraction = 1.0  # a smaller step holds until one is approved
        self.moves[record.id] = record
        self._executing = record
        if who == "auto":
            self.auto_steps += 1
        self._approved_at, self._present = self.clock(), None
        self._set_state(State.APPROVED, f"approved by {who}")
        self._worker = threading.Thread(target=self._execute, args=(p, record), name="approval-loop", daemon=True)
        self._worker.start()
        return record.id

    def reject(self, proposal_id: str, who: str, reason: str = "", fraction: float = 1.0) -> None:
        """Reject the open proposal, with the operator's reason (may be empty); the proposals
        that follow make ``fraction`` of the whole move (a smaller step) until one is approved.

        Raises:
            Conflict: not the open proposal.
            ValueError: ``fraction`` outside (0, 1].
        """
        if not (math.isfinite(fraction) and 0 < fraction <= 1):
            raise ValueError(f"fraction: expected a number in (0, 1], got {fraction!r}")
        with self._lock:
            p = self.proposal
            if p is None or p.id != proposal_id or p.stale or p.approved_by is not None:
                raise Conflict(f"proposal {proposal_id} is not the open proposal")
            p.stale = True
            self.fraction = fraction
            self.audit.record("rejection", proposal_id=p.id, who=who, reason=reason, fraction=fraction)
            self._window.clear()
            step = f"; the next proposals make {fraction:.0%} of the move" if fraction < 1 else ""
            self._set_state(State.MEASURING, f"proposal rejected by {who}" + (f": {reason}" if reason else "") + step)

    def apply_settings(self, settings: LoopSettings, sections: list[str]) -> None:
        """Take the config ``sections`` given of ``settings`` (``alignment``, ``limits``,
        ``loop``; others are not the loop's); the open proposal, made under the old ones, goes stale."""
        mine = [section for section in sections if section in ("alignment", "limits", "loop")]
        with self._lock:
            for section in mine:
                setattr(self.settings, section, getattr(settings, section))
            if mine:
                self.invalidate("the settings changed")

    def set_base_pose(self, arm: str, T_cam_base: Transform) -> None:
        """A new pose of an arm's base in the camera frame (hand-eye): the open proposal,
        planned with the old one, goes stale."""
        with self._lock:
            self.T_cam_base[arm] = T_cam_base
            self.invalidate(f"the base pose of arm {arm} changed")

    def invalidate(self, why: str) -> None:
        """The open proposal, made under settings no longer in force, goes stale; a new one
        follows from fresh frames."""
        with self._lock:
            self._stale_if_proposed(why)
            self._window.clear()
            if self.state == State.PROPOSED:
                self._set_state(State.MEASURING, why)

    def set_auto(self, on: bool, who: str) -> None:
        with self._lock:
            self.auto = bool(on)
            self.auto_steps = 0
            self.revision += 1
            self.audit.record("mode", who=who, auto=self.auto)
            if self.auto and self.state == State.PROPOSED and self.proposal and not self.proposal.stale:
                self._approve_locked(self.proposal.id, "auto")

    def set_alignment(self, *, mode: str, hold: str | None, who: str) -> None:
        with self._lock:
            a = self.settings.alignment = self.settings.alignment.model_copy(
                update={"mode": mode, "hold": hold or self.settings.alignment.hold})
            self.audit.record("alignment", who=who, mode=a.mode, hold=a.hold)
            self.invalidate("the alignment mode changed")

    def estop(self, who: str) -> None:
        """Emergency stop from any state: the controllers' e-stop threads take the byte at
        once (this never waits on a port), the state changes, and the record follows, outside
        the lock and never failing the stop (a record the disk cannot hold is counted and
        named: ``audit.status()``). The links resend until each controller confirms
        (``controllers.estop_confirmed``)."""
        try:
            self.controllers.estop()
            sent = ""
        except LinkError as exc:  # the state changes whatever the link says
            sent = f" (e-stop byte not sent: {exc}; use the hardware stop)"
        with self._lock:
            self._estops += 1
            self._last_estop_at = self.clock()
            self.auto = False
            self._set_state(State.ESTOPPED, f"emergency stop by {who}{sent}")
            if self.proposal is not None:
                self.proposal.stale = True
        self.audit.record("estop", who=who, sent=not sent)

    def release(self, who: str) -> None:
        """Leave the e-stop or fault state (operator): the controller's alarm is reset, and
        the controller must then be idle without an alarm. An e-stop pressed while the
        release ran wins: the station stays stopped.

        Raises:
            Conflict: nothing to release, a move still winding down, the controller not idle,
                or an e-stop came meanwhile.
        """
        with self._lock:
            if self.state not in (State.ESTOPPED, State.FAULT):
                raise Conflict(f"nothing to release: the station is {self.state.value}")
            if self._worker is not None and self._worker.is_alive():
                raise Conflict("a move is still being wound down; try again")
            since = self.clock() - self._last_estop_at
            if since < RELEASE_HOLDOFF_S:
                # A release that reaches the station just after an e-stop may have been sent
                # before it: the e-stop wins; the operator releases again a moment later.
                raise Conflict(f"an emergency stop was pressed {since:.2f} s ago; release again in a moment")
            estops = self._estops
        try:
            self.controllers.reset()
            controller = self.controllers.read_status()
        except LinkError as exc:
            raise Conflict(f"not released: the controller did not answer ({exc})") from None
        with self._lock:
            if self._estops != estops:
                try:
                    self.controllers.estop()  # the RESET may have cleared the later e-stop's alarm: stop again
                except LinkError:
                    pass  # the reason already says the e-stop's byte was not sent
                raise Conflict("not released: an emergency stop came while releasing")
            if controller["state"] != "idle" or controller["alarm"]:
                raise Conflict(f"not released: the controller is {controller['state']}"
                               + (f" (alarm {controller['alarm']})" if controller["alarm"] else ""))
            restart = self.controllers.restart
            if restart and not (self.state == State.FAULT and restart in self.reason):
                # A restart the operator has not been shown yet: shown now, released next.
                self._set_state(State.FAULT, restart)
                self.audit.record("fault", reason=restart)
                raise Conflict(f"not released: {restart}")
            self.controllers.acknowledge_restart()
            self.audit.record("release", who=who, previous=self.state.value)
            self._window.clear()
            self.proposal = None
            self._set_state(State.MEASURING, f"released by {who}")

    def start_stopped(self, state: State, reason: str) -> None:
        """Begin in ``estopped`` or ``fault`` (what the controller, or the last run, left)."""
        with self._lock:
            self._set_state(state, reason)
            self.audit.record("estop" if state == State.ESTOPPED else "fault", who="startup", reason=reason)

    def fault(self, reason: str) -> None:
        """Enter the fault state (from anything but the e-stop): no approvals until an
        operator releases it. A motion in progress is halted."""
        with self._lock:
            if self.state in (State.ESTOPPED, State.FAULT):
                return
            moving = self.state in (State.APPROVED, State.EXECUTING)
            self.auto = False
            if self.proposal is not None:
                self.proposal.stale = True
            self._set_state(State.FAULT, reason)
            self.audit.record("fault", reason=reason)
        if moving:
            try:
                self.controllers.stop()
            except LinkError as exc:
                with self._lock:
                    self._set_state(State.FAULT, f"{reason}; STOP not sent: {exc}")

    def check(self, camera_error: str = "", camera_making_s: float = 0.0) -> None:
        """The watchdog's look, a few times a second: a frame older than its limit
        (``assess.frame_limit_s``; ``camera_making_s``: ``CameraSource.making_s``), or a
        verification overdue, is a fault with its reason. Until the loop has had its first
        ``stable_frames`` frames (nothing can be proposed before), the first frame's limit
        holds: a camera, a renderer and the pipeline warming up on a busy machine are no
        lost camera."""
        now, lp = self.clock(), self.settings.loop
        with self._lock:
            warming = self._frames_seen < max(lp.stable_frames, 1)
            last = self._started_at if self._last_frame_at is None else self._last_frame_at
            age = now - max(last, self._resumed_at)
            # The newest frame was that much older on arrival; the next is in the making.
            limit = assess.frame_limit_s(lp.max_frame_age_s, self._last_made_s + camera_making_s, first=warming,
                                         suspended=self._suspended)
            overdue = self.state == State.VERIFYING and now - self._verify_after > lp.verify_timeout_s
        if age > limit:
            self.fault(f"no frame for {age:.1f} s" + (f": {camera_error}" if camera_error else ""))
        elif overdue:
            self.fault(f"no verification within {lp.verify_timeout_s:.0f} s after the move")

    @property
    def frame_age_s(self) -> float | None:
        """Seconds since the newest frame was captured (None before the first)."""
        last = self._last_frame_at
        return None if last is None else self.clock() - last

    @property
    def resumed_at(self) -> float:
        """When the last suspension (a calibration capture) ended, on the loop's clock
        (``-inf`` before any): frames captured before it may show its board."""
        return self._resumed_at

    @contextmanager
    def suspended(self, reason: str, who: str):
        """No proposals and no approvals while the station does something else with the
        arms or the projectors (calibration); it measures afresh afterwards.

        Raises:
            Conflict: unless the loop is idle (measuring, proposed or aligned).
        """
        with self._lock:
            if self.state not in IDLE:
                raise Conflict(f"the station is {self.state.value}; wait until it is idle")
            self.auto = False
            if self.proposal is not None:
                self.proposal.stale = True
            self._set_state(State.EXECUTING, f"{reason} (by {who})")
            self._suspended = True
        try:
            yield
        finally:
            with self._lock:
                self._suspended = False
                # The camera's frames went to the capture meanwhile: its silence is reckoned
                # from now, not from the last frame before the capture.
                self._resumed_at = self.clock()
                self._window.clear()
                if self.state == State.EXECUTING:  # not e-stopped meanwhile
                    self._set_state(State.MEASURING, f"done: {reason}")

    # ----- execution --------------------------------------------------------------------
    def _execute(self, proposal: Proposal, record: MoveRecord) -> None:
        try:
            self._execute_steps(proposal, record)
        except Exception as exc:  # a dead worker is a fault with its reason, never silence
            log.exception("the move thread failed")
            with self._lock:
                record.state, record.reason = "failed", f"move thread failed: {exc!r}"
            self.fault(record.reason)

    def _refresh_positions(self) -> None:
        """Where the arms are after a move: the next proposal starts from there."""
        try:
            self.controllers.read_status()
        except LinkError as exc:
            log.warning("trussalign: positions not read after the move: %s", exc)

    def _execute_steps(self, proposal: Proposal, record: MoveRecord) -> None:
        with self._lock:
            self.changed.wait_for(lambda: self._present is not None or self.state != State.APPROVED,
                                  self.settings.loop.max_frame_age_s)
            present = self._present
        # Each arm must be where the proposal found it (read now, outside the lock).
        drift = self._drift(proposal) if present == "" and self.state == State.APPROVED else ""
        with self._lock:
            if self.state != State.APPROVED or self._present != "" or drift:
                why = self._present or drift or ("no frame after the approval" if self.state == State.APPROVED
                                                 else self.reason)
                record.state, record.reason = "cancelled", why
                proposal.stale = True
                self.audit.record("stale", proposal_id=proposal.id, move_id=record.id, reason=why)
                if self.state == State.APPROVED:
                    self._window.clear()
                    self._set_state(State.MEASURING, f"not executed: {why}")
                self.changed.notify_all()
                return
            record.state, record.started_at = "executing", time.time()
            self._set_state(State.EXECUTING, f"executing proposal {proposal.id}")
        moved: set[str] = set()
        for i, (step, base_move) in enumerate(zip(proposal.plan.steps, proposal.moves)):
            with self._lock:
                if self.state != State.EXECUTING:
                    record.state, record.reason = "cancelled", self.reason
                    return
            # The first step of an arm starts where the proposal found it (a MOVETO refuses
            # if it is not there); each later one where the arm is after the step before:
            # its target is absolute, so an actuation error does not carry on.
            start = base_move.q_from if base_move.arm not in moved else self._readback(base_move.arm)
            moved.add(base_move.arm)
            move = send_step(self.controllers, self.audit, proposal.id, record.id, i, base_move, start)
            if move.state != MoveState.DONE:
                self._refresh_positions()
            with self._lock:
                if move.state != MoveState.DONE:
                    record.reason = f"step {i + 1} of {len(proposal.plan.steps)} ({step.beam} {step.kind}): {move.state.value}" \
                                    + (f": {move.reason}" if move.reason else "")
                    restart = self.controllers.restart
                    if restart:  # the restart named in full: what it affected, what to do
                        record.reason += f"; {restart}"
                    if self.state in (State.ESTOPPED, State.FAULT):  # halted on purpose: its reason stays
                        record.state = "cancelled"
                    else:
                        record.state = "failed"
                        self.auto = False
                        self._set_state(State.FAULT, record.reason)
                        self.audit.record("fault", proposal_id=proposal.id, move_id=record.id, reason=record.reason)
                    self.changed.notify_all()
                    return
                record.steps_done = i + 1
                self.changed.notify_all()
        self._refresh_positions()
        with self._lock:
            record.state = "done"
            self._verify_after = self.clock()
            self._window.clear()
            self._set_state(State.VERIFYING, f"waiting for frames after proposal {proposal.id}")

    def _drift(self, proposal: Proposal) -> str:
        try:
            positions = self.controllers.read_status()["positions"]
        except LinkError:
            return ""  # the MOVETO's own FROM check stands guard
        return drift(proposal, positions, self.controllers.models)

    def _readback(self, arm: str) -> np.ndarray:
        """The arm's position as its controller reads it now (its last known, if it does
        not answer: the MOVETO then refuses or the move fails with the reason)."""
        try:
            return self.controllers.read_status()["positions"][arm]
        except (LinkError, KeyError):
            return self.controllers.position(arm)

    def _verify(self, frame_id: int, m: Assessment) -> None:
        p, record = self.proposal, self._executing
        result = {**assess.verdict(before=p.before, predicted=p.plan.predicted, measured=m.misalignment,
                                   uncertainty=p.uncertainty, frame_sigma=p.frame_sigma,
                                   lever_mm=assess.lever_mm(p.plan.axes_after),
                                   actuation_tolerance=self.settings.loop.actuation_tolerance), "frame_id": frame_id}
        if record is not None:
            record.result = result
        self.history.append({"step": len(self.history) + 1, "ts": time.time(), "proposal_id": p.id,
                             "mode": p.plan.mode, **result})
        self.audit.record("result", proposal_id=p.id, move_id=record.id if record else None, **result)
        self._executing = None
        if result["surprise"]:
            self.reason = "result far from the prediction"
            if self.auto:
                self._auto_off("auto mode stopped: the result was far from the prediction")
        self._propose(frame_id, m)

    def _auto_off(self, why: str) -> None:
        self.auto = False
        self.reason = why
        self.audit.record("mode", who="auto", auto=False, reason=why)

    def _set_state(self, state: State, reason: str) -> None:
        self.state = state
        self.reason = reason
        self.revision += 1
        self.changed.notify_all()

    # ----- views ------------------------------------------------------------------------
    def status(self) -> dict:
        """Its part of ``/status``: state and reason, modes, the frames' age, what it decides on."""
        with self._lock:
            a, p = self.settings.alignment, self.current_proposal()
            age = self.frame_age_s
            return {"revision": self.revision, "state": self.state.value, "reason": self.reason,
                    "estop": self.state == State.ESTOPPED, "auto": self.auto, "auto_steps": self.auto_steps,
                    "alignment_mode": a.mode, "hold": a.hold,
                    "frame_age_ms": None if age is None else round(age * 1000, 1), "averaged": self.averaged,
                    "tolerance": a.tolerance.to_json(), "calibration_sigma": self.settings.calibration_sigma,
                    "proposal_id": p.id if p else None, "unsteady": self.unsteady}

    def preview(self) -> Plan | None:
        """The plan to draw in the image: the open proposal's, or the one being made."""
        with self._lock:
            p = self.proposal
            if p is None or not (self.state == State.PROPOSED and not p.stale or
                                 self.state in (State.APPROVED, State.EXECUTING) and p.approved_by is not None):
                return None
            return p.plan

    def current_proposal(self) -> Proposal | None:
        with self._lock:
            p = self.proposal
            if p is None or p.stale or self.state != State.PROPOSED:
                return None
            return p

    def wait_for(self, predicate: Callable[["ApprovalLoop"], bool], timeout_s: float) -> bool:
        """Block until ``predicate(self)`` holds (checked on every change) or the timeout."""
        with self.changed:
            return self.changed.wait_for(lambda: predicate(self), timeout_s)
