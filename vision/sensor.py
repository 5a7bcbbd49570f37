"""The simulated camera's lens and sensor: what they do to the radiance the renderer
(``vision.render``) forms. The lens (``Optics``) may blur (a Gaussian point-spread
function), vignette and be over- or under-exposed; the sensor (``Sensor``) adds shot and
read noise, saturates at full scale, quantises to ``grey_levels`` levels (stored as 8-bit)
and may store the frame as JPEG."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Optics:
    """What the lens and the exposure do to the light before the sensor.

    Attributes:
        blur_px: Standard deviation of a Gaussian point-spread function (defocus), pixels.
        vignetting: Fall-off at the image's corners (0.4: 40 % darker there), quadratic
            in the distance from the centre.
        gain: Exposure relative to the nominal (2: twice the light, so more saturates).
    """

    blur_px: float = 0.0
    vignetting: float = 0.0
    gain: float = 1.0


@dataclass(frozen=True)
class Sensor:
    """Noise, quantisation and anti-aliasing of the simulated camera.

    Attributes:
        read_noise: Standard deviation of the additive noise, fraction of full scale.
        shot_noise: Signal-dependent noise: standard deviation ``shot_noise * sqrt(value)``.
        grey_levels: Number of grey levels (256 for 8 bits, 16 for the 1988 digitiser).
        supersample: Rays per pixel along each image axis.
        jpeg_quality: When given, the frame is stored as a JPEG of this quality (1-100)
            and read back, as a camera or a file would deliver it.
    """

    read_noise: float = 0.01
    shot_noise: float = 0.01
    grey_levels: int = 256
    supersample: int = 2
    jpeg_quality: int | None = None


def apply_optics(radiance: np.ndarray, optics: Optics) -> np.ndarray:
    """The lens' blur and vignetting, and the exposure, applied to a radiance image."""
    if optics.blur_px > 0:
        radiance = cv2.GaussianBlur(radiance, (0, 0), optics.blur_px, borderType=cv2.BORDER_REPLICATE)
    if optics.vignetting > 0:
        h, w = radiance.shape
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
        radiance = radiance * (1 - optics.vignetting * r2)
    if optics.gain != 1.0:
        radiance = radiance * np.float32(optics.gain)
    return radiance


def noise_sigma(radiance: np.ndarray, sensor: Sensor) -> np.ndarray:
    """Per-pixel standard deviation of the sensor noise (read noise and shot noise)."""
    return np.sqrt(sensor.read_noise**2 + sensor.shot_noise**2 * np.maximum(radiance, 0)).astype(np.float32)


def expose(radiance: np.ndarray, sensor: Sensor, rng: np.random.Generator | None,
           sigma: np.ndarray | None = None) -> np.ndarray:
    """Turn radiance into a sensor frame: fresh noise, saturation, quantisation.

    Args:
        rng: The noise's generator (reproducible); None draws from OpenCV's per-thread
            generator instead, three times faster, for the live simulated camera.
        sigma: ``noise_sigma(radiance, sensor)``, when the caller keeps it for a still scene.

    Returns:
        (H, W) uint8 image; with ``grey_levels < 256`` the levels are spread over 0..255
        (16 levels give multiples of 17).
    """
    if sigma is None:
        sigma = noise_sigma(radiance, sensor)
    if rng is None:
        noise = np.empty(radiance.shape, np.float32)
        cv2.randn(noise, 0.0, 1.0)
    else:
        noise = rng.standard_normal(radiance.shape, dtype=np.float32)
    value = radiance + sigma * noise
    top = sensor.grey_levels - 1
    if top == 255:
        return cv2.convertScaleAbs(np.maximum(value, 0, out=value), alpha=255.0)  # rounds and saturates
    q = np.clip(np.rint(value * top), 0, top)
    return (q * (255 // top)).astype(np.uint8)


def store(image: np.ndarray, sensor: Sensor) -> np.ndarray:
    """The frame as the camera delivers it: through a JPEG round trip when the sensor stores JPEG."""
    if sensor.jpeg_quality is None:
        return image
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(sensor.jpeg_quality)])
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
