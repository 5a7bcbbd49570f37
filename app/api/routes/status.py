from fastapi import APIRouter

from app.api.deps import HubDep, StationDep, Viewer
from app.api.models import StatusOut
from app.api.status import status_of

router = APIRouter(tags=["status"])


@router.get("/status")
def get_status(station: StationDep, hub: HubDep, _: Viewer) -> StatusOut:
    """Station state, camera, serial link, e-stop, mode, frame rate and the frame's age."""
    return status_of(station, hub)
