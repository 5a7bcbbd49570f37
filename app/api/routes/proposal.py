from fastapi import APIRouter, HTTPException, Request, Response

from app.api.deps import Operator, Viewer
from app.api.models import ApproveOut
from app.loop import LoopError

router = APIRouter(tags=["proposal"])


@router.get("/proposal", responses={204: {"description": "no proposal (aligned, moving, e-stopped)"}})
def get_proposal(request: Request, _: Viewer):
    """The open proposal: id, frame, mode, steps (as ``trussalign plan`` prints them),
    prediction, the averaged measurement it was made from and its uncertainty."""
    p = request.app.state.station.loop.current_proposal()
    if p is None:
        return Response(status_code=204)
    return p.to_json()


@router.post("/proposal/{proposal_id}/approve", status_code=202, response_model=ApproveOut,
             responses={404: {}, 409: {"description": "stale or already approved"}, 423: {"description": "e-stopped"}})
def approve(proposal_id: str, request: Request, who: Operator) -> ApproveOut:
    """Execute the proposal's moves (once)."""
    try:
        return ApproveOut(move_id=request.app.state.station.loop.approve(proposal_id, who.name))
    except LoopError as exc:
        raise HTTPException(exc.status, str(exc)) from None


@router.post("/proposal/{proposal_id}/reject", responses={409: {}})
def reject(proposal_id: str, request: Request, who: Operator) -> dict:
    """Reject the proposal; a new one follows from the next stable frames."""
    try:
        request.app.state.station.loop.reject(proposal_id, who.name)
    except LoopError as exc:
        raise HTTPException(exc.status, str(exc)) from None
    return {"rejected": proposal_id}
