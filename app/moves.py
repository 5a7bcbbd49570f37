"""A proposal's way to the arms: its ``MoveRecord`` (``GET /moves/{id}``) and each step
sent through the controllers with its write-ahead, acknowledgement and outcome in the
audit log (``send_step``). The loop's execution thread calls it, outside the loop's lock."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.audit import AuditLog
from hardware.controllers import Controllers
from hardware.line import LinkError
from hardware.motion import Move, MoveState
from vision.positioner import ArmMove


@dataclass
class MoveRecord:
    """The execution of one approved proposal (``GET /moves/{id}``)."""

    id: str
    proposal_id: str
    state: str = "queued"  # queued | executing | done | failed | cancelled
    steps_total: int = 0
    steps_done: int = 0
    reason: str = ""
    result: dict | None = None
    duration_s: float = 0.0  # the moves' time at the arms' speeds
    started_at: float | None = None  # when the first step was sent (seconds since the epoch)

    def to_json(self) -> dict:
        return {"id": self.id, "proposal_id": self.proposal_id, "state": self.state,
                "steps_total": self.steps_total, "steps_done": self.steps_done, "reason": self.reason,
                "result": self.result, "duration_s": round(self.duration_s, 2), "started_at": self.started_at}


def send_step(controllers: Controllers, audit: AuditLog, proposal_id: str, move_id: str, step: int,
              m: ArmMove, start: np.ndarray) -> Move:
    """Send one step and wait for its end: ``done``, or why not.

    The command is recorded first, as a write-ahead a restart reconciles from (a record
    the disk cannot hold: ``AuditError``, and no move). A move whose fate is unknown may
    still be moving: it is halted (``STOP``) before anything else.

    Args:
        step: The step's index in its proposal.
        m: The step as its arm makes it.
        start: Where the arm must be (``MOVETO``'s ``FROM``).
    """
    audit.record("command", proposal_id=proposal_id, move_id=move_id, step=step, arm=m.arm,
                 rotvec_deg=m.rotvec_deg, translation_mm=m.translation_mm, position_to=m.q_to, required=True,
                 boot=getattr(controllers.controller_of(m.arm), "boot", None))
    move = controllers.move(m.arm, m.rotvec_deg, m.translation_mm, target=m.q_to, start=start, tol=m.tol)
    audit.record("ack", proposal_id=proposal_id, move_id=move_id, step=step, seq=move.seq,
                 state=move.state.value, reason=move.reason)
    if move.state == MoveState.ACCEPTED:
        controllers.wait(move)
    if move.state == MoveState.UNKNOWN:
        try:
            controllers.stop()
            move.reason += " (STOP sent)"
        except LinkError as exc:
            move.reason += f" (STOP not sent: {exc})"
    audit.record("outcome", proposal_id=proposal_id, move_id=move_id, step=step, seq=move.seq,
                 state=move.state.value, reason=move.reason)
    return move
