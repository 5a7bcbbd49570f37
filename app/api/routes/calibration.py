from fastapi import APIRouter, HTTPException, Request, Response

from app.api.deps import Admin
from app.loop import LoopError
from vision.calibrate import CalibrationRefused

router = APIRouter(tags=["calibration"])


@router.post("/calibration/arms/{label}", responses={404: {}, 409: {}, 422: {}})
def calibrate_arm(label: str, request: Request, who: Admin) -> dict:
    """Hand-eye: command known moves to arm ``label`` (rotations of 5 deg about its base axes,
    translations of 20 mm along them), measure the beam before and after each, solve for the
    base's pose in camera coordinates, undo the moves, and use the result (admin). Returns the
    pose (``rotvec_deg``, ``translation_mm``, as in ``[arms.LABEL]``) and the residuals."""
    try:
        return request.app.state.station.calibrate_arm(label, who=who.name)
    except LoopError as exc:
        raise HTTPException(exc.status, str(exc)) from None
    except CalibrationRefused as exc:
        raise HTTPException(422, str(exc)) from None


def _session(request: Request):
    app = request.app
    if getattr(app.state, "calibration", None) is None:
        from app.calibration import CalibrationSession

        app.state.calibration = CalibrationSession(app.state.station)
    return app.state.calibration


@router.get("/calibration")
def get_session(request: Request, _: Admin) -> dict:
    """The guided calibration's captures and its last result (admin)."""
    s = _session(request)
    return {"board": {"cols": s.cols, "rows": s.rows, "square_mm": s.square_mm},
            "captures": [c.summary() for c in s.captures.values()], "result": s.result,
            "planes": [p.name for p in request.app.state.station.calibration.planes]}


@router.post("/calibration/capture", responses={409: {}, 422: {}})
def capture(request: Request, who: Admin, kind: str = "camera", plane: str | None = None) -> dict:
    """Capture a camera view (projectors off) or a plane's lit/dark pair (admin)."""
    try:
        return _session(request).capture(kind, plane, who.name)
    except LoopError as exc:
        raise HTTPException(exc.status, str(exc)) from None
    except CalibrationRefused as exc:
        raise HTTPException(422, str(exc)) from None


@router.get("/calibration/captures/{capture_id}.jpg", response_class=Response)
def capture_jpeg(capture_id: int, request: Request, _: Admin) -> Response:
    """A capture with its detected corners (green) and stripe points (red)."""
    cap = _session(request).captures.get(capture_id)
    if cap is None:
        raise HTTPException(404, f"no capture {capture_id}")
    return Response(cap.preview_jpeg(), media_type="image/jpeg")


@router.post("/calibration/compute", responses={422: {}})
def compute(request: Request, _: Admin) -> dict:
    """Calibrate the camera and every light plane from the captures; the figures."""
    try:
        return _session(request).compute()
    except CalibrationRefused as exc:
        raise HTTPException(422, str(exc)) from None


@router.post("/calibration/save", responses={422: {}})
def save(request: Request, who: Admin) -> dict:
    """Write the computed calibration to the data folder (use it with ``[calibration] file``)."""
    try:
        return {"path": _session(request).save(who.name)}
    except CalibrationRefused as exc:
        raise HTTPException(422, str(exc)) from None


@router.delete("/calibration")
def clear(request: Request, _: Admin) -> dict:
    _session(request).clear()
    return {"captures": 0}
