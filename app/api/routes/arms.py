from fastapi import APIRouter

from app.api.deps import Operator, StationDep, Viewer
from app.api.models import ArmStatus, HomeOut, refusals
from app.homing import home_arm

router = APIRouter(tags=["arms"])


@router.get("/arms")
def get_arms(station: StationDep, _: Viewer) -> list[ArmStatus]:
    """Each arm as its controller describes it: kind, mechanism, axes, homed, position."""
    return [ArmStatus(**a) for c in station.controllers.status()["controllers"] for a in c["arms"]]


@router.post("/arms/{arm}/home", responses=refusals(404, 409, 423))
def home(arm: str, station: StationDep, who: Operator) -> HomeOut:
    """Home arm ``arm`` (operator): its axes driven to their reference switches, its position
    set anew. Needed after a start of a controller that lost its position (open-loop
    steppers); the station's loop is suspended meanwhile, the e-stop works as ever."""
    return HomeOut(arm=arm, state=home_arm(arm, loop=station.loop, controllers=station.controllers,
                                           audit=station.audit, who=who.name))
