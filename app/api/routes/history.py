from fastapi import APIRouter, Query, Request

from app.api.deps import Viewer

router = APIRouter(tags=["history"])


@router.get("/history")
def history(request: Request, _: Viewer, limit: int = Query(100, ge=1, le=5000)) -> dict:
    """The steps of this session (before, predicted, measured, surprise) and the newest
    audit-log events."""
    st = request.app.state.station
    return {"steps": st.loop.history, "audit": st.audit.events(limit=limit)}
