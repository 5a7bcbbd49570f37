from fastapi import APIRouter

from app.api.deps import HubDep, StationDep, Viewer
from app.api.models import StatusOut, WhoAmIOut
from app.api.status import status_of

router = APIRouter(tags=["status"])


@router.get("/status")
def get_status(station: StationDep, hub: HubDep, _: Viewer) -> StatusOut:
    """Station state, camera, serial link, e-stop, mode, frame rate and the frame's age."""
    return status_of(station, hub)


@router.get("/whoami")
async def whoami(who: Viewer) -> WhoAmIOut:
    """Who this token is and its role (viewer, operator, admin): the page shows what it may do."""
    return WhoAmIOut(name=who.name, role=who.role.name.lower())
