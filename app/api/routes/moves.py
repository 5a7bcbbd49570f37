from fastapi import APIRouter, HTTPException, Request

from app.api.deps import Viewer

router = APIRouter(tags=["moves"])


@router.get("/moves/{move_id}")
def get_move(move_id: str, request: Request, _: Viewer) -> dict:
    """``state``: queued, executing, done, failed or cancelled; progress; the verified result."""
    record = request.app.state.station.loop.moves.get(move_id)
    if record is None:
        raise HTTPException(404, f"no move {move_id!r}")
    return record.to_json()
