import math

from fastapi import APIRouter, HTTPException, Request, Response

from app.api.deps import Admin, StationDep
from app.api.models import ArmCalibrationOut, CalibrationSessionOut, CaptureOut, ClearedOut, SavedOut, refusals
from app.guided_calibration import calibrate_captures, check_with_bar
from app.handeye import calibrate_arm as hand_eye

router = APIRouter(tags=["calibration"])


@router.post("/calibration/arms/{label}", responses=refusals(404, 409))
def calibrate_arm(label: str, station: StationDep, who: Admin) -> ArmCalibrationOut:
    """Hand-eye: command known moves to arm ``label`` (rotations of 5 deg about its base axes,
    translations of 20 mm along them), measure the beam before and after each, solve for the
    base's pose in camera coordinates, undo the moves, and use the result (admin). Returns the
    pose (``rotvec_deg``, ``translation_mm``, as in ``[arms.LABEL]``) and the residuals."""
    return ArmCalibrationOut(**hand_eye(label, frames=station.frames, loop=station.loop, controllers=station.controllers,
                                        audit=station.audit, who=who.name))


@router.get("/calibration")
def get_session(station: StationDep, _: Admin) -> CalibrationSessionOut:
    """The guided calibration's captures and its last result (admin)."""
    s = station.calibration_session
    return CalibrationSessionOut(board={"cols": s.cols, "rows": s.rows, "square_mm": s.square_mm},
                                 captures=[c.summary() for c in s.captures.values()], result=s.result,
                                 planes=[p.name for p in s.planes], coverage=s.coverage())


@router.post("/calibration/capture", responses=refusals(409))
def capture(station: StationDep, who: Admin, kind: str = "camera", plane: str | None = None) -> CaptureOut:
    """Capture a camera view (projectors off), a plane's lit/dark pair, or a pose of a
    straight bar across every plane (``bar``: all projectors on) (admin)."""
    return CaptureOut(**station.calibration_session.capture(kind, plane, who.name))


@router.get("/calibration/captures/{capture_id}.jpg", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}}}, **refusals(404)})
def capture_jpeg(capture_id: int, station: StationDep, _: Admin) -> Response:
    """A capture with its detected corners (green) and stripe points (red)."""
    cap = station.calibration_session.captures.get(capture_id)
    if cap is None:
        raise HTTPException(404, f"no capture {capture_id}")
    return Response(cap.preview_jpeg(), media_type="image/jpeg")


@router.post("/calibration/compute", responses=refusals(409, 503))
async def compute(station: StationDep, request: Request, _: Admin) -> dict:
    """Calibrate the camera and every light plane from the captures; the figures (in the
    station's worker process for heavy requests)."""
    session = station.calibration_session
    calibration, result = await request.app.state.heavy.run(calibrate_captures, *session.compute_inputs(),
                                                            process=True)
    return session.computed(calibration, result)


@router.post("/calibration/check", responses=refusals(422, 503))
async def check(station: StationDep, request: Request, _: Admin, radius_mm: float | None = None) -> dict:
    """Check the calibration in force with a straight bar laid across every light plane:
    the bar captures (``capture?kind=bar``), each measured as two beams that must be coaxial
    and, with ``radius_mm``, of that radius (``calibrate verify``); per pose the figures and
    what failed, and the summary (``healthy``)."""
    if radius_mm is not None and not (math.isfinite(radius_mm) and radius_mm > 0):
        raise HTTPException(422, f"radius_mm: expected a positive number, got {radius_mm}")
    return await request.app.state.heavy.run(check_with_bar, *station.calibration_session.check_inputs(), radius_mm,
                                             process=True)


@router.post("/calibration/save", responses=refusals(409))
def save(station: StationDep, who: Admin) -> SavedOut:
    """Write the computed calibration to the data folder (use it with ``[calibration] file``)."""
    return SavedOut(path=station.calibration_session.save(who.name))


@router.delete("/calibration")
def clear(station: StationDep, _: Admin) -> ClearedOut:
    """Forget every capture and the computed result."""
    station.calibration_session.clear()
    return ClearedOut(captures=0)
