"""An arm move as the host knows it: what was asked, and every state its outcome can take.

A move is queued, sent, accepted, done, refused, cancelled or unknown, with the reason;
``changed`` is set at each change, for whoever waits on it.
"""

from __future__ import annotations

import threading
import uuid
from dataclasses import dataclass, field
from enum import Enum


class MoveState(str, Enum):
    QUEUED = "queued"  # created on the host, not yet sent
    SENT = "sent"  # written, no answer yet
    ACCEPTED = "accepted"  # the controller said ok: it will execute it once
    DONE = "done"
    REFUSED = "refused"  # the controller said err: nothing of it was executed
    CANCELLED = "cancelled"  # halted by STOP or the e-stop (possibly part-way)
    UNKNOWN = "unknown"  # the host could not learn the outcome; see reason

    @property
    def final(self) -> bool:
        return self in (MoveState.DONE, MoveState.REFUSED, MoveState.CANCELLED, MoveState.UNKNOWN)


@dataclass
class Move:
    """One arm move and what became of it."""

    arm: str
    rotvec_deg: tuple[float, float, float]
    translation_mm: tuple[float, float, float]
    id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    seq: int | None = None
    state: MoveState = MoveState.QUEUED
    reason: str = ""
    expected_s: float = 0.0
    kind: str = "MOVE"  # or MOVETO, HOME
    target: tuple[float, ...] | None = None  # MOVETO's position
    changed: threading.Event = field(default_factory=threading.Event, repr=False)
    settled: bool = False  # its outcome was decided by a controller's restart: nothing changes it

    def _set(self, state: MoveState, reason: str = "", *, settle: bool = False) -> None:
        if self.settled:
            return
        self.settled = settle
        if self.state.final and state != MoveState.UNKNOWN:
            # A late, definite answer may resolve an unknown outcome, nothing else changes.
            if self.state != MoveState.UNKNOWN:
                return
        self.state, self.reason = state, reason
        self.changed.set()
