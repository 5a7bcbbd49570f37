import time

from fastapi import APIRouter, Request

from app.api.deps import Viewer
from app.api.models import StatusOut

router = APIRouter(tags=["status"])


@router.get("/status", response_model=StatusOut)
def get_status(request: Request, _: Viewer) -> StatusOut:
    """Station state, camera, serial link, e-stop, mode and frame rate."""
    st = request.app.state.station
    loop = st.loop.status()
    latest = st.latest
    link = st.link
    return StatusOut(
        state=loop["state"], reason=loop["reason"], estop=loop["state"] == "estopped", auto=loop["auto"],
        alignment_mode=loop["mode"], hold=loop["hold"], method=st.method,
        frame_rate_hz=round(st.frame_rate_hz, 2),
        frame_id=latest.frame.id if latest else None,
        frame_age_ms=round((time.time() - latest.frame.timestamp) * 1000, 1) if latest else None,
        misalignment=loop["misalignment"],
        camera={**st.camera.status(), "error": st.camera_error},
        serial={"url": link.url, "connected": link.connected, "alarm": link.alarm, "reconnects": link.reconnects,
                "last_error": link.last_error, "corrupt_lines": link.corrupt_lines},
        proposal_id=loop["proposal_id"],
    )
