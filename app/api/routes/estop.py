from fastapi import APIRouter

from app.api.deps import Operator, StationDep, Viewer
from app.api.models import EstopOut, ReleaseOut

router = APIRouter(tags=["estop"])


@router.post("/estop")
def estop(station: StationDep, who: Viewer) -> EstopOut:
    """Emergency stop, from any state; any valid token may press it."""
    station.loop.estop(who.name)
    return EstopOut(state=station.loop.state.value, reason=station.loop.reason)


@router.post("/estop/release")
def release(station: StationDep, who: Operator) -> ReleaseOut:
    """Leave the e-stop (or fault) state; resets the controller's alarm. Operator role."""
    station.loop.release(who.name)
    return ReleaseOut(state=station.loop.state.value)
