from fastapi import APIRouter, HTTPException, Request
from pydantic import ValidationError

from app.api.deps import Admin, Operator, Viewer
from app.api.models import ModeIn
from app.config import StationConfig, describe
from vision.measure import METHODS

router = APIRouter(tags=["settings"])

LIVE = ("alignment", "limits", "loop")


@router.put("/mode")
def put_mode(body: ModeIn, request: Request, who: Operator) -> dict:
    """Manual approval or auto mode; the alignment mode (``hold``/``reference``) and held
    beam; the axis method (``fit``/``corners``). Operator role."""
    st = request.app.state.station
    if body.method is not None:
        if body.method not in METHODS:
            raise HTTPException(422, f"method: expected one of {', '.join(METHODS)}")
        st.set_method(body.method)
    if body.alignment is not None or body.hold is not None:
        hold = body.hold or st.loop.settings.hold
        labels = st.calibration.cylinders
        if hold not in labels:
            raise HTTPException(422, f"hold: expected one of {', '.join(labels)}, got {hold!r}")
        st.loop.set_alignment(mode=body.alignment or st.loop.settings.mode, hold=hold, who=who.name)
    if body.auto is not None:
        if body.auto and st.loop.state.value == "estopped":
            raise HTTPException(423, "the emergency stop is engaged")
        st.loop.set_auto(body.auto, who.name)
    return {"auto": st.loop.auto, "alignment": st.loop.settings.mode, "hold": st.loop.settings.hold,
            "method": st.method}


@router.get("/config")
def get_config(request: Request, _: Viewer) -> dict:
    """The station config in force (tokens left out)."""
    return request.app.state.station.config.model_dump(exclude={"auth"})


@router.put("/config")
def put_config(body: dict, request: Request, who: Admin) -> dict:
    """Change the config (admin). Sections given replace the current ones after validation;
    ``alignment``, ``limits`` and ``loop`` take effect at once, the others at the next start."""
    st = request.app.state.station
    current = st.config.model_dump()
    unknown = [k for k in body if k not in current]
    if unknown:
        raise HTTPException(422, f"unknown config section(s): {', '.join(unknown)}")
    merged = {**current, **body}
    try:
        new = StationConfig.model_validate(merged)
    except ValidationError as exc:
        raise HTTPException(422, describe(exc)) from None
    applied = [k for k in body if k in LIVE]
    st.apply_config(new, applied)
    st.audit.record("config", who=who.name, sections=list(body))
    return {"applied": applied, "restart_required": [k for k in body if k not in LIVE]}
