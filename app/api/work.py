"""The heavy requests' work, as functions of plain data: run in the worker process
(``HeavyWork.run(..., process=True)``), so that parsing a large upload or calibrating never
holds the station's interpreter. Each raises the typed error its route maps to HTTP."""

from __future__ import annotations

import json

from app.api.models import MeasureOut
from vision.calibration import Calibration, CalibrationError
from vision.images import decode_image
from vision.measure import Pipeline

# An uploaded calibration's camera may be at most this large (a 25-megapixel sensor): its
# images are decoded at that size, and a calibration claiming 32767 x 32767 px must not
# make the worker decode a gigabyte.
MAX_UPLOAD_PIXELS = 6144 * 4096


def measure_upload(*, calibration: Calibration | None, calibration_bytes: bytes | None, calibration_name: str,
                   image: tuple[str, bytes], dark: tuple[str, bytes] | None, method: str, radius_mm: float | None,
                   channel: str) -> dict:
    """``POST /measure``'s work: the uploaded calibration parsed (else the station's), the image
    and the dark frame decoded at its camera's size only (refused from the header otherwise),
    the frame measured; the ``MeasureOut`` fields.

    Raises:
        CalibrationError: the uploaded calibration is not valid (JSON, or a field).
        vision.images.ImageError: an image of another size, or unreadable.
    """
    if calibration_bytes is not None:
        try:
            data = json.loads(calibration_bytes)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
            raise CalibrationError(f"calibration {calibration_name!r}: not valid JSON: {exc}") from None
        calibration = Calibration.from_dict(data, source=calibration_name)
        cam = calibration.camera
        if cam.width * cam.height > MAX_UPLOAD_PIXELS:
            raise CalibrationError(f"calibration {calibration_name!r}: camera.width, camera.height: {cam.width} x "
                                   f"{cam.height} px; uploads are measured up to {MAX_UPLOAD_PIXELS // 10**6} megapixels")
    shape = (calibration.camera.height, calibration.camera.width)
    pixels = shape[0] * shape[1]
    img = decode_image(image[1], f"image {image[0]!r}", shape=shape, max_pixels=pixels, channel=channel)
    dk = decode_image(dark[1], f"dark frame {dark[0]!r}", shape=shape, max_pixels=pixels,
                      channel=channel) if dark is not None else None
    result = Pipeline(calibration, method=method, radius_mm=radius_mm).measure(img, dk)
    return MeasureOut(image=image[0], **result.to_json()).model_dump()
