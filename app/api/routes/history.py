from fastapi import APIRouter, Query

from app.api.deps import StationDep, Viewer
from app.api.models import HistoryOut

router = APIRouter(tags=["history"])


@router.get("/history")
def history(station: StationDep, _: Viewer, limit: int = Query(100, ge=1, le=5000)) -> HistoryOut:
    """The steps of this session (before, predicted, measured, surprise) and the newest
    audit-log events."""
    return HistoryOut(steps=station.loop.history, audit=station.audit.events(limit=limit))
