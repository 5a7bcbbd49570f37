from fastapi import APIRouter, HTTPException, Request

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
