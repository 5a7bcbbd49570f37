from fastapi import APIRouter, HTTPException, Request

from app.api.deps import Viewer

router = APIRouter(tags=["measurement"])


@router.get("/measurement")
def get_measurement(request: Request, _: Viewer) -> dict:
    """The latest frame's measurement: ``frame_id``, ``timestamp``, ``cylinders`` (as
    ``trussalign measure`` prints them) and ``misalignment`` (null unless both beams were found)."""
    latest = request.app.state.station.latest
    if latest is None:
        raise HTTPException(503, "no frame measured yet")
    js = dict(latest.json)
    js.pop("elapsed_ms", None)
    return {"frame_id": js["frame_id"], "timestamp": js["timestamp"], "cylinders": js["cylinders"],
            "misalignment": js["misalignment"], "elapsed_ms": latest.json.get("elapsed_ms")}
