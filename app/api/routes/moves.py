from fastapi import APIRouter, HTTPException

from app.api.deps import StationDep, Viewer
from app.api.models import MoveOut, refusals

router = APIRouter(tags=["moves"])


@router.get("/moves/{move_id}", responses=refusals(404))
def get_move(move_id: str, station: StationDep, _: Viewer) -> MoveOut:
    """``state``: queued, executing, done, failed or cancelled; progress; the verified result."""
    record = station.loop.moves.get(move_id)
    if record is None:
        raise HTTPException(404, f"no move {move_id!r}")
    return MoveOut.model_validate(record.to_json())
