from fastapi import APIRouter

from app.api.deps import Operator, StationDep, Viewer
from app.api.models import EstopOut, ReleaseOut, refusals

router = APIRouter(tags=["estop"])


@router.post("/estop")
async def estop(station: StationDep, who: Viewer) -> EstopOut:
    """Emergency stop, from any state; any valid token may press it. Served on the event
    loop itself (its token check too): no thread pool, no heavy worker, nothing another
    client can fill stands before it. The byte goes to the controller before the answer;
    ``/status``'s ``estop_confirmed`` says when the controller has confirmed it."""
    station.loop.estop(who.name)
    loop = station.loop
    return EstopOut(state=loop.state.value, reason=loop.reason, revision=loop.revision)


@router.post("/estop/release", responses=refusals(409, 429))
def release(station: StationDep, who: Operator) -> ReleaseOut:
    """Leave the e-stop (or fault) state; resets the controller's alarm. Operator role."""
    station.loop.release(who.name)
    return ReleaseOut(state=station.loop.state.value, revision=station.loop.revision)
