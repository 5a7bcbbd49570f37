from fastapi import APIRouter, Response

from app.api.deps import Operator, StationDep, Viewer
from app.api.models import ApproveIn, ApproveOut, ProposalOut, RejectIn, RejectOut, refusals
from app.refusals import Conflict

router = APIRouter(tags=["proposal"])


@router.get("/proposal", response_model=ProposalOut,
            responses={204: {"description": "no proposal (aligned, moving, e-stopped)"}})
def get_proposal(station: StationDep, _: Viewer):
    """The open proposal: id, frame, mode, steps (as ``trussalign plan`` prints them, with
    each step's move in its arm's base frame), prediction, the averaged measurement it was
    made from and its uncertainty."""
    p = station.loop.current_proposal()
    if p is None:
        return Response(status_code=204)
    return p.to_json()


@router.post("/proposal/{proposal_id}/approve", status_code=202, responses=refusals(404, 409, 423, 503))
def approve(proposal_id: str, station: StationDep, who: Operator, body: ApproveIn | None = None) -> ApproveOut:
    """Execute the proposal's moves (once). With ``frame_id`` (the frame the operator saw),
    409 when that frame is older than ``[loop] max_view_age_s`` as the approval is taken (a
    page that froze, a link that held the request). 503: the audit log cannot record the
    approval (a full disk): it is not taken."""
    if body is not None and body.frame_id is not None:
        limit = station.config.loop.max_view_age_s
        age = station.frames.age_of(body.frame_id)
        if age is None or age > limit:
            seen = f"{age:.1f} s old" if age is not None else "not one of the last frames"
            raise Conflict(f"the view this approval was given on (frame {body.frame_id}) is {seen}, beyond "
                           f"max_view_age_s = {limit:g} s: look at the live image and approve again")
    return ApproveOut(move_id=station.loop.approve(proposal_id, who.name))


@router.post("/proposal/{proposal_id}/reject", responses=refusals(409))
def reject(proposal_id: str, station: StationDep, who: Operator, body: RejectIn | None = None) -> RejectOut:
    """Reject the proposal, with a reason if given (kept in the audit log); a new one follows
    from the next stable frames, making ``fraction`` of the whole move if asked for a
    smaller step (until one is approved)."""
    body = body or RejectIn()
    station.loop.reject(proposal_id, who.name, body.reason, body.fraction)
    return RejectOut(rejected=proposal_id)
