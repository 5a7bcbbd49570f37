from fastapi import APIRouter, HTTPException

from app.api.deps import StationDep, Viewer
from app.api.models import MeasurementOut, refusals

router = APIRouter(tags=["measurement"])


@router.get("/measurement", responses=refusals(503))
def get_measurement(station: StationDep, _: Viewer) -> MeasurementOut:
    """The latest frame's measurement: ``frame_id``, ``timestamp``, ``cylinders`` (as
    ``trussalign measure`` prints them) and ``misalignment`` (null unless both beams were found)."""
    latest = station.latest
    if latest is None:
        raise HTTPException(503, "no frame measured yet")
    return MeasurementOut.model_validate(latest.json)
