from fastapi import APIRouter, HTTPException
from pydantic import ValidationError

from app.api.deps import Admin, Operator, StationDep, Viewer
from app.api.tokens import Role
from app.api.models import ConfigIn, ConfigOut, ModeIn, ModeOut, refusals
from app.config import StationConfig, describe
from app.loop import State
from app.refusals import Locked

router = APIRouter(tags=["settings"])

LIVE = ("alignment", "limits", "loop")
HIDDEN = "(hidden: admin only)"


def _mode(station) -> ModeOut:
    loop = station.loop
    return ModeOut(auto=loop.auto, alignment_mode=loop.settings.alignment.mode, hold=loop.settings.alignment.hold, method=station.method)


@router.get("/mode")
def get_mode(station: StationDep, _: Viewer) -> ModeOut:
    """Auto mode, alignment mode, held beam and axis method in force."""
    return _mode(station)


@router.put("/mode", responses=refusals(423))
def put_mode(body: ModeIn, station: StationDep, who: Operator) -> ModeOut:
    """Manual approval or auto mode (``auto``); the alignment mode (``hold``/``reference``)
    and held beam; the axis method (``fit``/``corners``). Operator role."""
    loop = station.loop
    if body.hold is not None and body.hold not in station.calibration.beams:
        raise HTTPException(422, f"hold: expected one of {', '.join(station.calibration.beams)}, "
                                 f"got {body.hold!r}")
    if body.auto and loop.state == State.ESTOPPED:
        raise Locked("the emergency stop is engaged")
    if body.method is not None:
        station.set_method(body.method)
    if body.alignment_mode is not None or body.hold is not None:
        loop.set_alignment(mode=body.alignment_mode or loop.settings.alignment.mode, hold=body.hold, who=who.name)
    if body.auto is not None:
        loop.set_auto(body.auto, who.name)
    return _mode(station)


@router.get("/config")
def get_config(station: StationDep, who: Viewer) -> dict:
    """The station config in force (tokens left out), as in the config file; below the admin
    role the camera's source is hidden too (a stream URL can carry its credentials)."""
    config = station.config.model_dump(exclude={"auth"})
    if who.role < Role.ADMIN:
        config["camera"]["source"] = HIDDEN
    return config


@router.put("/config")
def put_config(body: ConfigIn, station: StationDep, who: Admin) -> ConfigOut:
    """Change the config (admin). Sections given replace the current ones after validation;
    ``alignment``, ``limits`` and ``loop`` take effect at once (the open proposal goes
    stale), the others at the next start."""
    given = body.model_dump(exclude_unset=True)
    try:
        new = StationConfig.model_validate({**station.config.model_dump(), **given})
    except ValidationError as exc:
        raise HTTPException(422, describe(exc)) from None
    hold = new.alignment.hold
    if hold not in station.calibration.beams:
        raise HTTPException(422, f"alignment.hold: expected one of {', '.join(station.calibration.beams)}, "
                                 f"got {hold!r}")
    applied = [k for k in given if k in LIVE]
    station.apply_config(new, applied)
    station.audit.record("config", who=who.name, sections=list(given))
    return ConfigOut(applied=applied, restart_required=[k for k in given if k not in LIVE])
