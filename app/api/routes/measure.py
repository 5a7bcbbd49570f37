import json
from typing import Literal

from typing import Annotated

from fastapi import APIRouter, Depends, File, HTTPException, Query, Request, UploadFile

from app.api.deps import Principal, StationDep
from app.api.guard import limited
from app.api.models import MeasureOut, refusals
from vision.calibration import Calibration, CalibrationError
from vision.images import ImageError, UnreadableImage, decode_image
from vision.measure import Pipeline

router = APIRouter(tags=["measure"])

MAX_UPLOAD_BYTES = 32 * 1024 * 1024
async def _read(upload: UploadFile, what: str) -> bytes:
    data = await upload.read(MAX_UPLOAD_BYTES + 1)
    if len(data) > MAX_UPLOAD_BYTES:
        raise HTTPException(413, f"{what} {upload.filename!r} is larger than {MAX_UPLOAD_BYTES // 2**20} MiB")
    if not data:
        raise HTTPException(422, f"{what} {upload.filename!r} is empty")
    return data


@router.post("/measure", responses=refusals(413, 415, 429, 503))
async def measure(station: StationDep, request: Request, _: Annotated[Principal, Depends(limited("measure"))],
                  image: UploadFile = File(...), dark: UploadFile | None = File(None),
                  calibration: UploadFile | None = File(None), method: Literal["fit", "corners"] = Query("fit"),
                  radius_mm: float | None = Query(None, gt=0, allow_inf_nan=False),
                  channel: Literal["grey", "red", "green", "blue"] = Query("grey")) -> MeasureOut:
    """Measure an uploaded image (and optional dark frame), with the station's calibration
    or an uploaded one, as ``trussalign measure`` would. Nothing reaches the arms. An image
    of another size than the calibration's camera is refused from its header, before it is
    decoded; the work runs in the station's one worker for heavy requests (503 when busy),
    at most two a second per token (429)."""
    cal = station.calibration
    if calibration is not None:
        raw = await _read(calibration, "calibration")
        try:
            cal = Calibration.from_dict(json.loads(raw), source=calibration.filename or "calibration")
        except json.JSONDecodeError as exc:
            raise HTTPException(422, f"calibration {calibration.filename!r}: not valid JSON: {exc}") from None
        except CalibrationError as exc:
            raise HTTPException(422, str(exc)) from None
    shape = (cal.camera.height, cal.camera.width)
    image_bytes = await _read(image, "image")
    dark_bytes = await _read(dark, "dark frame") if dark is not None else None

    def work():
        pixels = shape[0] * shape[1]
        img = decode_image(image_bytes, f"image {image.filename!r}", shape=shape, max_pixels=pixels, channel=channel)
        dk = decode_image(dark_bytes, f"dark frame {dark.filename!r}", shape=shape, max_pixels=pixels,
                          channel=channel) if dark_bytes is not None else None
        return Pipeline(cal, method=method, radius_mm=radius_mm).measure(img, dk)

    try:
        result = await request.app.state.heavy.run(work)
    except UnreadableImage as exc:
        raise HTTPException(415, str(exc)) from None
    except ImageError as exc:
        raise HTTPException(422, str(exc)) from None
    return MeasureOut(image=image.filename, **result.to_json())
