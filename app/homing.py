"""Homing an arm on the running station (``POST /arms/{arm}/home``): an operator's move
like any other, with the loop suspended while it runs and the e-stop as ever."""

from __future__ import annotations

from app.audit import AuditLog
from app.loop import ApprovalLoop
from app.refusals import Conflict, NotFound
from hardware.controllers import Controllers
from hardware.motion import MoveState


def home_arm(arm: str, *, loop: ApprovalLoop, controllers: Controllers, audit: AuditLog, who: str) -> str:
    """Drive arm ``arm`` to its reference switches (its controller's ``HOME``) and wait.

    Returns:
        The outcome, ``done``.

    Raises:
        NotFound: no such arm.
        Conflict: the station is not idle (e-stopped, in fault, moving), or the homing did
            not finish (its outcome and reason are named; the station faults).
    """
    if arm not in controllers.arms:
        raise NotFound(f"no arm {arm!r} (the controllers drive {', '.join(controllers.arms) or 'none'})")
    audit.record("command", who=who, arm=arm, phase="home", required=True)
    with loop.suspended(f"homing arm {arm}", who):
        move = controllers.home(arm)
        if move.state == MoveState.ACCEPTED:
            controllers.wait(move)
        audit.record("outcome", who=who, arm=arm, phase="home", seq=move.seq, state=move.state.value,
                     reason=move.reason)
    controllers.read_status()
    if move.state != MoveState.DONE:
        why = f"homing arm {arm}: {move.state.value}" + (f": {move.reason}" if move.reason else "")
        loop.fault(why)
        raise Conflict(why)
    loop.invalidate(f"arm {arm} homed")
    return move.state.value
