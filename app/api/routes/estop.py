from fastapi import APIRouter, HTTPException, Request

from app.api.deps import Operator, Viewer
from app.loop import LoopError

router = APIRouter(tags=["estop"])


@router.post("/estop")
def estop(request: Request, who: Viewer) -> dict:
    """Emergency stop, from any state; any valid token may press it."""
    loop = request.app.state.station.loop
    loop.estop(who.name)
    return {"state": loop.state.value, "reason": loop.reason}


@router.post("/estop/release", responses={409: {}})
def release(request: Request, who: Operator) -> dict:
    """Leave the e-stop (or fault) state; resets the controller's alarm. Operator role."""
    loop = request.app.state.station.loop
    try:
        loop.release(who.name)
    except LoopError as exc:
        raise HTTPException(exc.status, str(exc)) from None
    return {"state": loop.state.value}
