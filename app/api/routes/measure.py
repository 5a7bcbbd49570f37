from functools import partial
from typing import Literal

from fastapi import APIRouter, File, HTTPException, Query, Request, UploadFile

from app.api.deps import StationDep, Viewer
from app.api.models import MeasureOut, refusals
from app.api.work import measure_upload
from vision.calibration import CalibrationError
from vision.images import ImageError, UnreadableImage

router = APIRouter(tags=["measure"])

MAX_UPLOAD_BYTES = 32 * 1024 * 1024  # an image or a dark frame
# A calibration is a few kilobytes (a station's: under one); this is a thousand times that.
MAX_CALIBRATION_BYTES = 1024 * 1024


async def _read(upload: UploadFile, what: str, limit: int | None = None) -> bytes:
    limit = MAX_UPLOAD_BYTES if limit is None else limit
    data = await upload.read(limit + 1)
    if len(data) > limit:
        raise HTTPException(413, f"{what} {upload.filename!r} is larger than {limit // 2**20} MiB")
    if not data:
        raise HTTPException(422, f"{what} {upload.filename!r} is empty")
    return data


@router.post("/measure", responses=refusals(413, 415, 429, 503))
async def measure(station: StationDep, request: Request, _: Viewer,
                  image: UploadFile = File(...), dark: UploadFile | None = File(None),
                  calibration: UploadFile | None = File(None), method: Literal["fit", "corners"] = Query("fit"),
                  radius_mm: float | None = Query(None, gt=0, allow_inf_nan=False),
                  channel: Literal["grey", "red", "green", "blue"] = Query("grey")) -> MeasureOut:
    """Measure an uploaded image (and optional dark frame), with the station's calibration
    or an uploaded one, as ``trussalign measure`` would. Nothing reaches the arms. An image
    of another size than the calibration's camera is refused from its header, before it is
    decoded; the uploads are parsed and measured in the station's one worker process for
    heavy requests (503 when busy), one at a time and at most two a second per token (429)."""
    raw = await _read(calibration, "calibration", MAX_CALIBRATION_BYTES) if calibration is not None else None
    image_bytes = await _read(image, "image")
    dark_bytes = await _read(dark, "dark frame") if dark is not None else None
    work = partial(measure_upload, calibration=None if raw is not None else station.calibration,
                   calibration_bytes=raw, calibration_name=(calibration.filename or "calibration") if calibration else "",
                   image=(image.filename, image_bytes), dark=(dark.filename, dark_bytes) if dark_bytes is not None else None,
                   method=method, radius_mm=radius_mm, channel=channel)
    try:
        return MeasureOut(**await request.app.state.heavy.run(work, process=True))
    except CalibrationError as exc:
        raise HTTPException(422, str(exc)) from None
    except UnreadableImage as exc:
        raise HTTPException(415, str(exc)) from None
    except ImageError as exc:
        raise HTTPException(422, str(exc)) from None
