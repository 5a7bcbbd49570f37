"""What the approval loop proposes: a ``Proposal`` made from an assessed window and a
plan (each step as its arm can make it), and whether the arms are still where a proposal
found them (``drift``). Pure: data in, data out; the loop (``app/loop.py``) holds them."""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass, replace

import numpy as np

from app.assess import Assessment
from app.config import LimitsConfig
from vision.geometry import Transform
from vision.planner import Plan, move_json
from vision.positioner import ArmModel, ArmMove, realise


@dataclass
class Proposal:
    id: str
    frame_id: int
    plan: Plan
    moves: tuple[ArmMove, ...]  # one per plan step as its arm makes it; empty if an arm's base pose is unknown
    before: dict[str, float]
    uncertainty: dict[str, float]
    frame_sigma: dict[str, float]
    created: float
    duration_s: float = 0.0  # at the arms' speeds
    checked: str = ""  # what the plan was checked against
    stale: bool = False
    approved_by: str | None = None

    def to_json(self) -> dict:
        out = {"id": self.id, "frame_id": self.frame_id, **self.plan.to_json(), "measured": self.before,
               "uncertainty": self.uncertainty, "created": self.created, "duration_s": round(self.duration_s, 2),
               "checked": self.checked}
        for step, move in zip(out["steps"], self.moves):
            step["move"] = {**move_json(move.arm, move.rotvec_deg, move.translation_mm),
                            "position_from": [round(float(v), 6) for v in move.q_from],
                            "position_to": [round(float(v), 6) for v in move.q_to]}
        return out


def propose(frame_id: int, m: Assessment, result: Plan, T_cam_base: dict[str, Transform],
            models: dict[str, ArmModel], positions: dict[str, np.ndarray], limits: LimitsConfig) -> Proposal:
    """The proposal of a plan made from ``m``: each step as its arm can make it (within its
    degrees of freedom and soft limits, the prediction from what the arms will really do),
    unless an arm's base pose is unknown (then no moves: shown, not approvable).

    Raises:
        vision.positioner.LimitsError: a step would take an arm beyond its soft limits.
    """
    moves: tuple[ArmMove, ...] = ()
    notes: tuple[str, ...] = ()
    if all(step.beam in T_cam_base for step in result.steps):
        made = realise(result, T_cam_base, models, positions)
        result = replace(result, predicted=made.predicted, axes_after=made.axes_after)
        moves, notes = made.moves, made.notes
    checked = (f"every step within {limits.max_step_deg:g} deg and {limits.max_step_mm:g} mm; each beam's middle "
               f"inside the workspace {list(limits.workspace_min_mm)} to {list(limits.workspace_max_mm)} mm; "
               "each arm within its soft limits" + "".join(f"; {n}" for n in notes))
    return Proposal(uuid.uuid4().hex[:12], frame_id, result, moves, m.misalignment, m.uncertainty, m.frame_sigma,
                    time.time(), sum(move.duration_s for move in moves), checked)


def drift(proposal: Proposal, positions: dict[str, np.ndarray], models: dict[str, ArmModel]) -> str:
    """Why the proposal no longer fits where the arms are (moved by hand, by another
    client, or the controller lost its position), or "" when each is where it was (within
    its move's tolerance)."""
    seen = set()
    for m in proposal.moves:
        if m.arm in seen or m.arm not in positions:
            continue
        seen.add(m.arm)
        model = models[m.arm]
        tol = np.array([m.tol[0] if u == "deg" else m.tol[1] for u in model.units])
        off = np.abs(positions[m.arm] - m.q_from)
        if np.any(off > tol):
            k = int(np.argmax(off / tol))
            return (f"arm {m.arm} is not where the proposal found it ({model.axes[k]} off by "
                    f"{off[k]:.3f} {model.units[k]}); measuring afresh")
    return ""
