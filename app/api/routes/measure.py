import json

import cv2
import numpy as np
from fastapi import APIRouter, File, HTTPException, Query, Request, UploadFile

from app.api.deps import Viewer
from vision.calibration import Calibration, CalibrationError
from vision.measure import METHODS, ImageError, Pipeline

router = APIRouter(tags=["measure"])

MAX_UPLOAD_BYTES = 32 * 1024 * 1024


async def _read(upload: UploadFile, what: str) -> bytes:
    data = await upload.read(MAX_UPLOAD_BYTES + 1)
    if len(data) > MAX_UPLOAD_BYTES:
        raise HTTPException(413, f"{what} {upload.filename!r} is larger than {MAX_UPLOAD_BYTES // 2**20} MiB")
    if not data:
        raise HTTPException(422, f"{what} {upload.filename!r} is empty")
    return data


def _decode(data: bytes, what: str, name: str | None) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise HTTPException(415, f"{what} {name!r} is not an image OpenCV can read (PNG, JPEG, TIFF, BMP)")
    return img


@router.post("/measure")
async def measure(request: Request, _: Viewer, image: UploadFile = File(...), dark: UploadFile | None = File(None),
                  calibration: UploadFile | None = File(None), method: str = Query("fit"),
                  radius_mm: float | None = Query(None, gt=0)) -> dict:
    """Measure an uploaded image (and optional dark frame), with the station's calibration
    or an uploaded one, as ``trussalign measure`` would. Nothing reaches the arms."""
    if method not in METHODS:
        raise HTTPException(422, f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    cal = request.app.state.station.calibration
    if calibration is not None:
        raw = await _read(calibration, "calibration")
        try:
            cal = Calibration.from_dict(json.loads(raw), source=calibration.filename or "calibration")
        except json.JSONDecodeError as exc:
            raise HTTPException(422, f"calibration {calibration.filename!r}: not valid JSON: {exc}") from None
        except CalibrationError as exc:
            raise HTTPException(422, str(exc)) from None
    img = _decode(await _read(image, "image"), "image", image.filename)
    dk = _decode(await _read(dark, "dark frame"), "dark frame", dark.filename) if dark is not None else None
    shape = (cal.camera.height, cal.camera.width)
    for arr, what, name in ((img, "image", image.filename), (dk, "dark frame", dark.filename if dark else None)):
        if arr is not None and arr.shape != shape:
            raise HTTPException(422, f"{what} {name!r} is {arr.shape[1]}x{arr.shape[0]} pixels, the calibration's "
                                     f"camera is {shape[1]}x{shape[0]}")
    try:
        result = Pipeline(cal, method=method, radius_mm=radius_mm).measure(img, dk)
    except ImageError as exc:
        raise HTTPException(422, str(exc)) from None
    return {"image": image.filename, **result.to_json()}
