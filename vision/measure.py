"""One frame to beam axes: stripes, their light planes, triangulation, axis estimation.

``Pipeline(calibration).measure(image, dark)`` is the one way the station, the CLI, the
bench and the tests measure a frame. The result's ``to_json()`` is the schema printed by
``trussalign measure``.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vision.axis import Corners, CylinderFit, find_corners, fit_cylinder, stripe_contour, variogram_model
from vision.calibration import Calibration, LightPlane
from vision.geometry import Axis, line_plane_intersection, median, perpendicular_basis, unit
from vision.stripes import Stripe, StripeParams, centring_signal, centroid_along, detect_stripes

METHODS = ("fit", "corners")
# Broken stripes (``Pipeline._join``): at most this many pieces make one stripe, joined
# among the longest candidates of a plane, and the joined circle's RMS at most this
# fraction of its radius.
MAX_PIECES = 3
MAX_JOIN_CANDIDATES = 8
SHORT_PIECE_POINTS = 48  # a straight stripe shorter than this may be a piece of a shallow arc
JOIN_RMS_FRACTION = 0.03


class ImageError(ValueError):
    """An image file that cannot be measured, with the reason."""


class UnreadableImage(ImageError):
    """Not an image at all (empty, or no format OpenCV reads)."""


CHANNELS = ("grey", "red", "green", "blue")


def to_grey(img: np.ndarray, channel: str = "grey", *, name: str = "image") -> np.ndarray:
    """The one colour conversion: an 8-bit frame of the stripe's channel.

    Args:
        img: (H, W) grey, or (H, W, 3|4) BGR(A) as OpenCV reads it.
        channel: ``grey`` (luminance), or the colour of a line laser seen by a colour camera
            (``red``, ``green``, ``blue``): the stripe measured on its own channel.
        name: Names the image in messages.

    Raises:
        ImageError: an unknown channel, or a colour channel asked of a grey image.
    """
    if channel not in CHANNELS:
        raise ImageError(f"{name}: channel: expected one of {', '.join(CHANNELS)}, got {channel!r}")
    if img.ndim == 2:
        if channel != "grey":
            raise ImageError(f"{name}: the image is grey; channel {channel!r} needs a colour image")
        return img
    if channel == "grey":
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img[:, :, {"blue": 0, "green": 1, "red": 2}[channel]])


def load_image(path: str | Path, *, shape: tuple[int, int] | None = None, channel: str = "grey") -> np.ndarray:
    """Read an image file as an 8-bit frame of ``channel`` (see ``decode_image``).

    Raises:
        ImageError: unreadable, or of another size than ``shape``.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ImageError(f"{path}: cannot read image: {exc.strerror}") from None
    return decode_image(data, str(path), shape=shape, channel=channel)


def image_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from an image file's header, without decoding it: PNG, JPEG,
    BMP, TIFF and PNM; None for another format or a header that cannot be read.

    A file of a few kilobytes can decode to gigabytes; its header says so first.
    """
    try:
        if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
            return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        if data[:2] == b"BM" and len(data) >= 26:
            w = int.from_bytes(data[18:22], "little", signed=True)
            h = int.from_bytes(data[22:26], "little", signed=True)
            return abs(w), abs(h)
        if data[:2] == b"\xff\xd8":  # JPEG: the first start-of-frame marker has the size
            i = 2
            while i + 9 < len(data):
                if data[i] != 0xFF:
                    return None
                marker = data[i + 1]
                if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                    i += 2
                    continue
                length = int.from_bytes(data[i + 2:i + 4], "big")
                if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                    return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
                i += 2 + length
            return None
        if data[:4] in (b"II*\x00", b"MM\x00*"):  # TIFF: tags 256 and 257 of the first directory
            order = "little" if data[:2] == b"II" else "big"
            ifd = int.from_bytes(data[4:8], order)
            count = int.from_bytes(data[ifd:ifd + 2], order)
            size = {}
            for k in range(count):
                e = data[ifd + 2 + 12 * k: ifd + 14 + 12 * k]
                tag, kind = int.from_bytes(e[0:2], order), int.from_bytes(e[2:4], order)
                if tag in (256, 257):
                    size[tag] = int.from_bytes(e[8:10] if kind == 3 else e[8:12], order)
            return (size[256], size[257]) if len(size) == 2 else None
        if data[:1] == b"P" and data[1:2] in b"123456":  # PNM: "P5 <w> <h> ..." with comments
            words, i = [], 2
            while len(words) < 2 and i < min(len(data), 4096):
                while i < len(data) and data[i:i + 1].isspace():
                    i += 1
                if data[i:i + 1] == b"#":
                    while i < len(data) and data[i:i + 1] not in b"\r\n":
                        i += 1
                    continue
                j = i
                while j < len(data) and not data[j:j + 1].isspace():
                    j += 1
                words.append(int(data[i:j]))
                i = j
            return (words[0], words[1]) if len(words) == 2 else None
    except (ValueError, IndexError):
        return None
    return None


def decode_image(data: bytes, name: str, *, shape: tuple[int, int] | None = None,
                 max_pixels: int | None = None, channel: str = "grey") -> np.ndarray:
    """Decode an image file's bytes as an 8-bit grey frame: the one image loader of the
    CLI, the API and the replay camera.

    Colour images give the ``channel`` asked for (``to_grey``); 16-bit images are scaled to
    8 bits.

    Args:
        data: The file's bytes (any format OpenCV reads).
        name: Names the image in messages (its path or upload name).
        shape: Expected ``(height, width)``, e.g. the calibration's.
        max_pixels: When given (images from untrusted clients), the header must say the
            size, and it must be at most this many pixels (and ``shape``), before anything
            is decoded.

    Raises:
        ImageError: not an image OpenCV reads, of another size than ``shape``, or (with
            ``max_pixels``) larger or of a size its header does not say.
    """
    if max_pixels is not None:
        size = image_size(data)
        if size is None:
            raise UnreadableImage(f"{name}: cannot tell the image's size from its header "
                                  "(send PNG, JPEG, BMP, TIFF or PNM)")
        if size[0] * size[1] > max_pixels or (shape is not None and (size[1], size[0]) != tuple(shape)):
            raise ImageError(f"{name}: image is {size[0]}x{size[1]} pixels, "
                             + (f"the calibration's camera is {shape[1]}x{shape[0]}" if shape is not None
                                else f"at most {max_pixels} pixels are taken"))
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None:
        raise UnreadableImage(f"{name}: cannot read image (empty, or not an image format OpenCV reads)")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"{name}: unsupported pixel type {img.dtype}; expected 8- or 16-bit")
    img = to_grey(img, channel, name=name)
    if shape is not None and img.shape != tuple(shape):
        raise ImageError(
            f"{name}: image is {img.shape[1]}x{img.shape[0]} pixels, the calibration's camera is "
            f"{shape[1]}x{shape[0]}")
    return img


def short_reason(reason: str) -> str:
    """The first words of a beam's reason for not being found, before its figures (for labels
    and tallies): e.g. ``"implausible radius"``, ``"too uncertain to act on"``."""
    return reason.split(":")[0].split(" (")[0]


@dataclass(frozen=True)
class PlaneStripe:
    """A stripe assigned to a light plane, with what was derived from it."""

    plane: LightPlane
    stripe: Stripe
    points_mm: np.ndarray  # (N, 3) triangulated centre points, camera frame
    centre_px: np.ndarray  # (N, 2) the centre points those came from, distorted pixels
    corners: Corners | None
    corner_point_mm: np.ndarray | None  # the 1988 method's point of this plane
    weights: np.ndarray | None = None  # (N,) relative inverse variances of the points' radial residuals
    # (2, N) what blur may do to the points' radial residuals with the radius free, mm, a
    # pattern per row: the curved line's pull toward its centre of curvature
    # (``Pipeline._blur_bias_mm``) and its shift where the stripe's light changes along it
    # (``_blur_slope_px``); None with the radius given.
    blur_mm: np.ndarray | None = None
    # (N,) what shifting this stripe as a whole does to its points' radial residuals, mm, by
    # its profiles' mean skew, what dividing by the albedo moved them and what texture may
    # move it by (``_recentre``, ``_texture_shift_px``): a shift no residual shows.
    skew_mm: np.ndarray | None = None


@dataclass(frozen=True)
class BeamMeasurement:
    """The measured axis of one beam, or why it could not be measured."""

    label: str
    found: bool
    method: str
    reason: str | None = None
    direction: np.ndarray | None = None
    axis_points_mm: np.ndarray | None = None  # (k, 3), one per light plane, calibration order
    radius_mm: float | None = None
    rms_mm: float | None = None
    direction_sigma_deg: float | None = None
    position_sigma_mm: float | None = None
    axis_points_sigma_mm: np.ndarray | None = None  # (k,) the axis' sigma where it crosses each plane
    stripes: tuple[PlaneStripe, ...] = ()
    fit: CylinderFit | None = None

    def to_json(self) -> dict[str, Any]:
        if not self.found:
            return {"label": self.label, "found": False, "reason": self.reason}
        return {
            "label": self.label,
            "found": True,
            "method": self.method,
            "direction": _round(self.direction, 7),
            "axis_points": [_round(p, 4) for p in self.axis_points_mm],
            "radius_mm": _round(self.radius_mm, 4),
            "rms_mm": _round(self.rms_mm, 4),
            "direction_sigma_deg": _round(self.direction_sigma_deg, 5),
            "position_sigma_mm": _round(self.position_sigma_mm, 5),
            "axis_points_sigma_mm": None if self.axis_points_sigma_mm is None else _round(self.axis_points_sigma_mm, 5),
        }

    def axis(self) -> Axis:
        """The measured axis with its standard deviations (0 where the method has none).

        Raises:
            ValueError: the beam was not found.
        """
        if not self.found:
            raise ValueError(f"beam {self.label} not found: {self.reason}")
        return Axis(self.label, np.asarray(self.axis_points_mm, dtype=float), np.asarray(self.direction, dtype=float),
                    self.direction_sigma_deg or 0.0, self.position_sigma_mm or 0.0)


@dataclass(frozen=True)
class Measurement:
    """Every beam of the calibration, measured from one frame."""

    beams: tuple[BeamMeasurement, ...]
    stripes: tuple[Stripe, ...]
    elapsed_ms: float

    def beam(self, label: str) -> BeamMeasurement:
        return next(c for c in self.beams if c.label == label)

    def axes(self) -> dict[str, Axis]:
        """The axes of the beams found, by label, in calibration order."""
        return {c.label: c.axis() for c in self.beams if c.found}

    def to_json(self) -> dict[str, Any]:
        return {"elapsed_ms": round(self.elapsed_ms, 3), "cylinders": [b.to_json() for b in self.beams]}  # the published key


def _undistort_each(camera, point_sets: list[np.ndarray]) -> list[np.ndarray]:
    """Undistort several point sets in one call: its cost is per call more than per point."""
    if not point_sets:
        return []
    counts = np.cumsum([len(p) for p in point_sets])[:-1]
    return np.split(camera.undistort(np.concatenate(point_sets)), counts)


def _round(value, digits: int):
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        return [round(float(v), digits) for v in value]
    return round(float(value), digits)


def plausibility(fit: CylinderFit, parts: list[PlaneStripe], radius_mm: float | None, *, max_tilt_deg: float,
                 radius_tolerance: float) -> str | None:
    """Why a fitted beam cannot be the beam of these light planes, or None: the tests a good
    fit to the wrong stripes does not pass (the fit's own residuals are not among them).

    - **Direction**: within ``max_tilt_deg`` of the normal of the beam's light planes (set
      across it); a cylinder along the camera's depth can fit two broken stripes well.
    - **Radius**: every stripe's median distance from the axis within ``radius_tolerance``
      of ``radius_mm`` (given) or of the fitted radius (free): a stripe on a thinner tube
      behind the beam is not on the beam.
    - **Side**: every stripe on the half of the cylinder that faces the camera, and where
      the axis crosses its light plane (within the radius of it).

    Args:
        fit: The cylinder fitted to the stripes' points (camera frame, mm).
        parts: The stripes, one per light plane of the beam.
        radius_mm: The beams' radius when given.

    Returns:
        The test that failed and by how much, or None.
    """
    d = fit.direction
    normal = np.sum([p.plane.normal * np.sign(p.plane.normal @ parts[0].plane.normal) for p in parts], axis=0)
    tilt = math.degrees(math.acos(min(1.0, abs(float(d @ normal)) / float(np.linalg.norm(normal)))))
    if tilt > max_tilt_deg:
        return f"implausible direction: {tilt:.1f} deg from its light planes' normal (at most {max_tilt_deg:.0f})"
    radius = radius_mm or fit.radius_mm
    acrosses = [(p.points_mm - fit.point_mm) - np.outer((p.points_mm - fit.point_mm) @ d, d) for p in parts]
    radii = [median(np.linalg.norm(a, axis=1)) for a in acrosses]
    if radius_mm is not None:
        worst = max(range(len(parts)), key=lambda k: abs(radii[k] - radius_mm))
        if abs(radii[worst] - radius_mm) > radius_tolerance * radius_mm:
            return (f"implausible radius: the stripe of plane {parts[worst].plane.name} lies {radii[worst]:.1f} mm "
                    f"from the axis, the beams' radius is {radius_mm:.1f} mm (within {100 * radius_tolerance:.0f} %)")
    elif max(radii) > (1 + radius_tolerance) * min(radii):
        lo, hi = int(np.argmin(radii)), int(np.argmax(radii))
        return (f"implausible radius: the stripes of planes {parts[lo].plane.name} and {parts[hi].plane.name} lie "
                f"{radii[lo]:.1f} and {radii[hi]:.1f} mm from the axis (one beam: within {100 * radius_tolerance:.0f} %)")
    for p, across in zip(parts, acrosses):
        # The camera (the origin) sees the half of the surface whose normal faces it.
        axis_pt = line_plane_intersection(fit.point_mm, d, p.plane.normal, p.plane.offset_mm)
        to_camera = -axis_pt - float(-axis_pt @ d) * d  # across the axis, towards the camera
        facing = float(np.mean(across @ to_camera > 0))
        if facing < 0.9:
            return (f"implausible side: {100 * (1 - facing):.0f} % of the stripe of plane {p.plane.name} is on the "
                    "far side of the beam from the camera")
        centre = p.points_mm.mean(axis=0)
        if float(np.linalg.norm(centre - axis_pt)) > 1.2 * radius:
            return (f"implausible crossing: the axis meets plane {p.plane.name} "
                    f"{float(np.linalg.norm(centre - axis_pt)):.1f} mm from its stripe (radius {radius:.1f} mm)")
    return None


@dataclass(frozen=True)
class _Candidate:
    """One stripe (or the pieces of one broken stripe, joined) triangulated on one light
    plane, with a circle fitted in that plane."""

    pieces: tuple[int, ...]  # indices of the detected stripes it is made of, in order along it
    stripe: Stripe  # those stripes as one
    points_mm: np.ndarray
    centre_mm: np.ndarray
    radius_mm: float
    rms_mm: float  # of the points about the circle, in the plane


def _arc_length(points: np.ndarray) -> np.ndarray:
    """The length along a polyline (N, D) from its first point to each of its points, (N,)."""
    arc = np.zeros(len(points))
    np.cumsum(np.sqrt((np.diff(points, axis=0) ** 2).sum(axis=1)), out=arc[1:])
    return arc


def _away_from_ends(centre_px: np.ndarray, reach_px: float, gap_px: float = 3.0) -> np.ndarray:
    """Which points of a stripe (in order along it) lie at least ``reach_px`` along it from
    its ends and from any gap (consecutive points more than ``gap_px`` apart)."""
    step = np.sqrt((np.diff(centre_px, axis=0) ** 2).sum(axis=1))
    gap = step > gap_px
    arc = np.zeros(len(centre_px))
    if not gap.any():  # one piece: the common case
        np.cumsum(step, out=arc[1:])
        return (arc >= reach_px) & (arc[-1] - arc >= reach_px)
    piece = np.concatenate([[0], np.cumsum(gap)])
    np.cumsum(np.where(gap, 0.0, step), out=arc[1:])
    first = np.searchsorted(piece, piece, side="left")
    last = np.searchsorted(piece, piece, side="right") - 1
    return (arc - arc[first] >= reach_px) & (arc[last] - arc >= reach_px)


def _blur_slope_px(centre_px: np.ndarray, gen: np.ndarray, peak: np.ndarray, blur_var_px: float,
                   span: int = 3) -> np.ndarray:
    """How far blur may move each centre of a stripe along the generator where the stripe's
    light changes along it, px (signed, along ``gen``).

    A Gaussian point-spread function of variance ``sigma^2`` mixes into each point the
    light of its neighbours across the generator. Where the stripe runs obliquely to the
    generator, those neighbours' centres lie ahead and behind along it, and where the
    stripe's light changes along the stripe (toward the limbs, where it fades, and at the
    edges of dirt) the brighter side weighs more: the centre moves along the generator by
    about ``sigma^2 (g . t) d ln(peak) / du``, ``t`` the stripe's tangent and ``u`` the
    length along it (a straight stripe's exact shift is that over ``1 - (g . t)^2``; on
    noise-free renders of beams, blur of 3 px against none, the stripes' ends moved 0.2-0.6
    px, 0.9 to 1.3 times the product without that factor, and in its sense). The ends so
    moved turn the axis or push it back, which the residuals never show. ``sigma^2`` is not
    known (the stripe's width is the light sheet's and the blur's together):
    ``blur_var_px``, the whole width taken as blur, bounds it, loosely where the blur is
    slight.

    Args:
        centre_px: (N, 2) the stripe's centres, in order along it.
        gen: (N, 2) the generator's unit image direction at each.
        peak: (N,) their profiles' peaks.
        blur_var_px: The blur's variance, px^2, or a bound of it.
        span: The slopes are taken over this many points either side.
    """
    n = len(peak)
    if n < 2 * span + 1 or not np.isfinite(blur_var_px):
        return np.zeros(n)
    arc = _arc_length(centre_px)
    log_peak = np.log(np.maximum(peak.astype(np.float64), 1e-3))
    idx = np.arange(n)
    ahead, behind = np.minimum(idx + span, n - 1), np.maximum(idx - span, 0)
    du = arc[ahead] - arc[behind]
    slope = np.where(du > 0, (log_peak[ahead] - log_peak[behind]) / np.where(du > 0, du, 1.0), 0.0)
    tangent = centre_px[ahead] - centre_px[behind]
    tangent /= np.maximum(np.sqrt((tangent ** 2).sum(axis=1, keepdims=True)), 1e-9)
    return blur_var_px * np.einsum("ij,ij->i", gen, tangent) * slope


def _texture_shift_px(points_mm: np.ndarray, peak: np.ndarray, width_px: np.ndarray, px_per_mm: np.ndarray
                      ) -> float:
    """How far texture on the surface may move a stripe's centre as a whole, px along the
    generator (one standard deviation).

    The stripe's light is scaled by the surface's albedo: a slope ``b`` of its logarithm
    (per mm) across the stripe moves each profile's centroid by ``b`` times the profile's
    variance, and the fit never sees the part common to the whole stripe (it moves the axis
    instead; with a slow texture that part is most of it). Texture is as rough along the
    stripe as across it, so the stripe's own peaks tell: their logarithm along the stripe,
    less a smooth trend (the light's fall-off toward the limbs), is the sensor's white noise
    plus texture of variance ``c`` correlated over ``l`` mm (``variogram_model``). Its
    slopes are about ``sqrt(c) / l``, weighted by ``l^2 / (l^2 + w^2)`` (texture finer than
    the profile's width ``w`` averages out within it, and the correlation that neighbouring
    profiles' shared pixels give their noise is that fine), and their mean over the stripe's
    ``n (1 - rho) / (1 + rho)`` independent stretches is what moves it as a whole. Where the
    albedo was divided out (``centroid_along``) this bounds what is left.

    Args:
        points_mm: (N, 3) the stripe's points, in order along it.
        peak: (N,) its profiles' peaks above their baselines.
        width_px: (N,) their widths at half the peak, px along the generator.
        px_per_mm: (N,) the image's scale along the generator at each point.
    """
    ok = peak > 0
    if not ok.all():
        points_mm, peak, width_px, px_per_mm = points_mm[ok], peak[ok], width_px[ok], px_per_mm[ok]
    n = len(peak)
    if n < 12:
        return 0.0
    arc = _arc_length(points_mm)
    log_peak = np.log(peak.astype(np.float64))
    # Less its quadratic trend, by the normal equations (t in [0, 1]: well conditioned).
    t = arc / max(arc[-1], 1e-9)
    t2 = t * t
    s0, s1, s2, s3, s4 = float(n), float(t.sum()), float(t2.sum()), float(t2 @ t), float(t2 @ t2)
    ok, coef = cv2.solve(np.array([[s4, s3, s2], [s3, s2, s1], [s2, s1, s0]]),
                         np.array([[t2 @ log_peak], [t @ log_peak], [log_peak.sum()]]), flags=cv2.DECOMP_CHOLESKY)
    if not ok:
        return 0.0
    a, b, c0 = coef.ravel()
    _, c, rho = variogram_model(log_peak - (a * t2 + b * t + c0))
    if not (c > 0 and 0 < rho < 1):
        return 0.0
    corr_mm = -(arc[-1] / (n - 1)) / math.log(rho)
    variance_px = (median(width_px) / 2.355) ** 2
    scale = float(px_per_mm.mean())
    slope_per_mm = (math.sqrt(c) / corr_mm * corr_mm ** 2 / (corr_mm ** 2 + variance_px / scale ** 2)
                    / math.sqrt(max(1.0, n * (1 - rho) / (1 + rho))))
    return variance_px * slope_per_mm / scale


def _reversed(stripe: Stripe) -> Stripe:
    """A stripe with its points in the opposite order."""
    return replace(stripe, centre_px=stripe.centre_px[::-1], normal_px=stripe.normal_px[::-1], peak=stripe.peak[::-1])


def _circle(points_mm: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Kasa circle through points in a plane of normal ``normal``: ``(centre_mm, radius_mm,
    rms_mm)``, the RMS of the points' distances from the circle."""
    e1, e2 = perpendicular_basis(normal)
    mean = points_mm.mean(axis=0)
    ab = (points_mm - mean) @ np.stack([e1, e2], axis=1)
    m = np.column_stack([2 * ab, np.ones(len(ab))])
    ok, sol = cv2.solve(m.T @ m, (m.T @ (ab * ab).sum(axis=1))[:, None], flags=cv2.DECOMP_CHOLESKY)
    sol = sol.ravel()
    r = math.sqrt(max(float(sol[2] + sol[0] ** 2 + sol[1] ** 2), 0.0)) if ok else 0.0
    dist = np.linalg.norm(ab - sol[:2], axis=1) - r
    return mean + sol[0] * e1 + sol[1] * e2, r, float(np.sqrt(np.mean(dist * dist)))


def _joined(stripes: list[Stripe]) -> Stripe:
    """Pieces of one stripe (in order along it) as one stripe."""
    boxes = np.array([s.bbox for s in stripes])
    return Stripe(np.concatenate([s.centre_px for s in stripes]), np.concatenate([s.normal_px for s in stripes]),
                  np.concatenate([s.peak for s in stripes]),
                  (int(boxes[:, 0].min()), int(boxes[:, 1].min()), int(boxes[:, 2].max()), int(boxes[:, 3].max())),
                  median(np.array([s.width_px for s in stripes])))


@dataclass
class Pipeline:
    """The measurement pipeline for one calibration.

    Args:
        calibration: Camera and light planes.
        method: ``"fit"`` (robust cylinder fit, default) or ``"corners"`` (the 1988 method).
        radius_mm: The beams' radius when known; the fit then holds it fixed.
        stripe_params: Stripe detector settings.
    """

    calibration: Calibration
    method: str = "fit"
    radius_mm: float | None = None
    stripe_params: StripeParams = field(default_factory=StripeParams)
    # Stripes whose cylinder fit leaves an RMS above this fraction of the radius do not
    # belong to one beam (a wrong plane changes the apparent radius by the planes' depth
    # ratio, tens of per cent).
    max_rms_fraction: float = 0.1
    # Plausibility, whatever the fit's residuals say (``plausibility``): a beam's axis
    # within this cone of its light planes' normal (they are set across it), ...
    max_tilt_deg: float = 45.0
    # ... and each stripe at the beam's radius from the axis, within this fraction.
    radius_tolerance: float = 0.1
    # A beam is reported found only when its axis is known well enough to act on: at four
    # standard deviations, its direction within half a degree and its axis points within
    # 2 mm (the bench's gross errors). A fit the data cannot support (dirt, texture, a free
    # radius on a short arc) says so instead of giving a number.
    max_direction_sigma_deg: float = 0.125
    max_position_sigma_mm: float = 0.5

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        if self.radius_mm is not None and not self.radius_mm > 0:
            raise ValueError(f"radius: expected a positive number of mm, got {self.radius_mm!r}")
        self._f_px = float(np.sqrt(self.calibration.camera.matrix[0, 0] * self.calibration.camera.matrix[1, 1]))

    def measure(self, image: np.ndarray, dark: np.ndarray | None = None) -> Measurement:
        """Measure every beam of the calibration in one frame.

        Args:
            image: (H, W) uint8 frame with the projectors on, of the calibration's size.
            dark: (H, W) uint8 frame with the projectors off, or None.
        """
        t0 = time.perf_counter()
        cam = self.calibration.camera
        if image.shape != (cam.height, cam.width) or (dark is not None and dark.shape != image.shape):
            raise ImageError(f"frame is {image.shape[1]}x{image.shape[0]}, the camera is {cam.width}x{cam.height}")
        # Straight regions (a wall) are set aside before their centre lines are traced;
        # OpenCV's fixed-point undistortion (hundredths of a pixel) is ample to judge that.
        stripes = detect_stripes(image, dark, self.stripe_params, set_aside=lambda line_px: self._straight(
            cv2.undistortPoints(line_px.reshape(-1, 1, 2), cam.matrix, cam.distortion).reshape(-1, 2)))
        xy = _undistort_each(cam, [s.centre_px if s.traced else s.centre_px[:0] for s in stripes])
        # Curved stripes may be a beam's; short straight ones only a piece of one (a short
        # piece of a shallow arc looks straight), to be joined with others on its curve.
        curved = [i for i, p in enumerate(xy) if stripes[i].traced and not self._straight(p)]
        pieces = [i for i, p in enumerate(xy) if stripes[i].traced and i not in curved and len(p) < SHORT_PIECE_POINTS]
        candidates = self._candidates(curved, pieces, xy, stripes)
        used: set[int] = set()
        results: dict[str, BeamMeasurement] = {}
        labels = self.calibration.beams
        # Beams whose best assignment is clearest go first and claim their stripes.
        pending = list(labels)
        while pending:
            best = None
            for label in pending:
                choice = self._assign(label, candidates, used)
                if best is None or choice[0] < best[0]:
                    best = (choice[0], label, choice[1], choice[2])
            _, label, combo, reason = best
            pending.remove(label)
            if combo is None:
                results[label] = BeamMeasurement(label, False, self.method, reason=reason)
                continue
            used.update(i for c in combo for i in c.pieces)
            results[label] = self._measure_beam(label, combo, stripes, image, dark)
        elapsed_ms = (time.perf_counter() - t0) * 1000
        return Measurement(tuple(results[label] for label in labels), tuple(stripes), elapsed_ms)

    def _straight(self, xy: np.ndarray) -> bool:
        """Whether a stripe is a straight line in the undistorted image.

        A light plane meets a beam in an ellipse, whose image is a conic that is clearly
        curved unless the camera lies nearly in the light plane (where nothing could be
        triangulated). Straight stripes fall on flat surfaces, such as a wall.

        Straight means both: the points' robust spread across their least-squares line, and
        their bow (the mean offset of the middle half of the points from the outer half:
        half an arc's sagitta), below 0.3 px or 1 % of the length. The spread alone misses a
        short, shallow arc whose coarse centre line (``detect_stripes``' set-aside test,
        quantised to a pixel) is flat but for its ends.

        Args:
            xy: (N, 2) undistorted normalised points, in order along the stripe.
        """
        n = len(xy)
        q = n // 4
        if q == 0:
            return False
        px = xy * self._f_px
        # The least-squares line (the points' principal axis); OpenCV's costs a fifth of numpy's.
        vx, vy, x0, y0 = cv2.fitLine(px.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
        across = (px[:, 1] - y0) * vx - (px[:, 0] - x0) * vy
        tolerance = max(0.3, 0.01 * abs(float((px[-1] - px[0]) @ (vx, vy))))
        # The line passes through the points' centroid: their offsets sum to zero, so the
        # middle's mean offset less the outer half's is the middle's sum times n / (m (n - m)).
        m = n - 2 * q
        bow = float(across[q:n - q].sum()) * n / (m * (n - m))
        spread = 1.4826 * median(np.abs(across - median(across)))
        return spread < tolerance and abs(bow) < tolerance

    def _candidates(self, curved: list[int], pieces: list[int], xy: list[np.ndarray], stripes: list[Stripe]
                    ) -> dict[str, list[_Candidate]]:
        """Triangulate stripes on every light plane and fit a circle to each in the plane (Kasa).

        All stripes on all planes at once: one triangulation per plane, and per stripe and
        plane the 3x3 normal equations of ``x^2 + y^2 = 2 cx x + 2 cy y + c``
        (linear in ``cx, cy, c``, in the plane's own coordinates) from sums over its points.

        Returns:
            Per plane name, the stripes that can lie on that plane: their points meet it in
            front of the camera, their circle's centre lies beyond the arc (the camera sees
            the convex side of a beam) and, when the radius is given, the circle's radius is
            within a factor of two of it. Broken stripes joined (``_join``) are among them;
            ``pieces`` (and curved stripes that fail those tests alone, too short for them)
            may be parts of a joined one, not candidates alone.
        """
        planes = self.calibration.planes
        out: dict[str, list[_Candidate]] = {plane.name: [] for plane in planes}
        indices = curved + pieces
        if not indices:
            return out
        alone_ok = set(curved)
        counts = np.array([len(xy[i]) for i in indices])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rays = np.concatenate([xy[i] for i in indices])
        pts = np.stack([plane.triangulate(rays) for plane in planes])  # (P, N, 3)
        mean = np.add.reduceat(pts, starts, axis=1) / counts[:, None]
        basis = np.array([np.stack(perpendicular_basis(p.normal), axis=1) for p in planes])  # (P, 3, 2)
        ab = np.einsum("pnk,pkj->pnj", pts - np.repeat(mean, counts, axis=1), basis)
        a, b = ab[..., 0], ab[..., 1]
        q = a * a + b * b
        sums = np.add.reduceat(np.stack([a * a, a * b, b * b, a, b, q * a, q * b, q], axis=-1), starts, axis=1)
        saa, sab, sbb, sa, sb, sqa, sqb, sq = np.moveaxis(sums, -1, 0)
        n = np.broadcast_to(counts.astype(float), saa.shape)
        normal = np.stack([np.stack([4 * saa, 4 * sab, 2 * sa], axis=-1),
                           np.stack([4 * sab, 4 * sbb, 2 * sb], axis=-1),
                           np.stack([2 * sa, 2 * sb, n], axis=-1)], axis=-2)
        rhs = np.stack([2 * sqa, 2 * sqb, sq], axis=-1)
        finite = np.isfinite(normal).all(axis=(-2, -1)) & np.isfinite(rhs).all(axis=-1)  # NaN: a ray missed
        sol = np.zeros_like(rhs)
        if finite.any():
            sol[finite] = np.linalg.solve(normal[finite] + 1e-12 * np.eye(3), rhs[finite][..., None])[..., 0]
        cx, cy, c = np.moveaxis(sol, -1, 0)
        r2 = c + cx * cx + cy * cy
        centre = mean + np.einsum("pkj,psj->psk", basis, sol[..., :2])
        for k, plane in enumerate(planes):
            pool = []
            for s, i in enumerate(indices):
                points = pts[k, starts[s]:starts[s] + counts[s]]
                if not (finite[k, s] and r2[k, s] > 0 and (points[:, 2] > 0).all()):
                    continue
                radius = math.sqrt(r2[k, s])
                dist = np.linalg.norm(points - centre[k, s], axis=1) - radius
                cand = _Candidate((i,), stripes[i], points, centre[k, s], radius, float(np.sqrt(np.mean(dist * dist))))
                pool.append(cand)
                if i in alone_ok and self._circle_fits(cand):
                    out[plane.name].append(cand)
            joined = [c for c in self._join(plane, pool) if self._circle_fits(c)]
            # A stripe whose pieces join is taken whole: its parts are not candidates apart.
            parts = [set(c.pieces) for c in joined]
            out[plane.name] = [c for c in out[plane.name] + joined
                               if not any(set(c.pieces) < other for other in parts)]
        return out

    def _circle_fits(self, cand: _Candidate) -> bool:
        """Whether a stripe's circle in its plane can be a beam's: its centre beyond the arc
        (the camera sees the convex side of a beam) and, when the radius is given, its radius
        within a factor of two of it."""
        mean = cand.points_mm.mean(axis=0)
        if (cand.centre_mm - mean) @ mean <= 0:
            return False
        return self.radius_mm is None or 0.5 * self.radius_mm < cand.radius_mm < 2.0 * self.radius_mm

    def _join(self, plane: LightPlane, cands: list[_Candidate]) -> list[_Candidate]:
        """Broken stripes joined: pieces (dirt, a scratch, a narrow occluder) whose points lie
        on one circle in this light plane, in turn along it without overlapping, become one
        more candidate (up to ``MAX_PIECES`` pieces; the pieces stay candidates too).

        Two pieces join when the circle through both fits them about as well as each alone
        (RMS at most ``JOIN_RMS_FRACTION`` of the radius and at most twice the worse piece's
        plus a tenth of a millimetre), with a radius within the radius tolerance of the
        given one; free, the joined stripe is judged with the others (``_assign``,
        ``plausibility``).
        """
        if len(cands) < 2:
            return []
        singles = sorted(cands, key=lambda c: -len(c.points_mm))[:MAX_JOIN_CANDIDATES]
        seen: set[frozenset[int]] = set()
        joined: list[_Candidate] = []
        frontier = singles
        for _ in range(MAX_PIECES - 1):
            grown = []
            for a in frontier:
                for b in singles:
                    key = frozenset(a.pieces + b.pieces)
                    if b.pieces[0] in a.pieces or key in seen:
                        continue
                    seen.add(key)
                    c = self._try_join(plane, a, b)
                    if c is not None:
                        grown.append(c)
            joined += grown
            frontier = grown
        return joined

    def _try_join(self, plane: LightPlane, a: _Candidate, b: _Candidate) -> _Candidate | None:
        """``a`` and ``b`` as one stripe, or None when they are not on one circle in turn."""
        # Pieces of one stripe lie within a beam's width of each other (a stripe of another
        # beam, triangulated on this plane, lies hundreds of millimetres away).
        reach = 2.5 * (self.radius_mm or max(a.radius_mm, b.radius_mm))
        ends_a, ends_b = a.points_mm[[0, -1]], b.points_mm[[0, -1]]
        if np.min(np.linalg.norm(ends_a[:, None] - ends_b[None], axis=2)) > reach:
            return None
        pts = np.concatenate([a.points_mm, b.points_mm])
        centre, radius, rms = _circle(pts, plane.normal)
        if self.radius_mm is not None and abs(radius - self.radius_mm) > self.radius_tolerance * self.radius_mm:
            return None
        if rms > JOIN_RMS_FRACTION * radius or rms > 2 * max(a.rms_mm, b.rms_mm) + 0.1:
            return None
        # In turn along the circle: the pieces' angular ranges (about the circle's centre,
        # from the direction of their joint middle) do not overlap.
        ref = unit(a.points_mm.mean(axis=0) + b.points_mm.mean(axis=0) - 2 * centre)
        side = np.cross(plane.normal, ref)

        def angles(c: _Candidate) -> np.ndarray:
            v = c.points_mm - centre
            return np.arctan2(v @ side, v @ ref)

        ang_a, ang_b = angles(a), angles(b)
        if min(ang_a.max(), ang_b.max()) > max(ang_a.min(), ang_b.min()):
            return None
        order = [(a, ang_a), (b, ang_b)] if ang_a.min() < ang_b.min() else [(b, ang_b), (a, ang_a)]
        # Each piece's points in the order of the angle.
        stripes_in_turn = [c.stripe if ang[-1] >= ang[0] else _reversed(c.stripe) for c, ang in order]
        points_in_turn = [c.points_mm if ang[-1] >= ang[0] else c.points_mm[::-1] for c, ang in order]
        return _Candidate(order[0][0].pieces + order[1][0].pieces, _joined(stripes_in_turn),
                          np.concatenate(points_in_turn), centre, radius, rms)

    def _assign(self, label: str, candidates: dict[str, list[_Candidate]], used: set[int],
                ) -> tuple[float, tuple[_Candidate, ...] | None, str | None]:
        """Choose one stripe per light plane of a beam: the set that best fits one cylinder.

        Returns:
            ``(score, candidates, reason)``: the RMS of a quick cylinder fit (mm; 0 when
            only one set is possible, which the full fit then checks) and the chosen
            candidates in plane order, or ``(inf, None, reason)``.
        """
        planes = self.calibration.planes_of(label)
        if len(planes) < 2:
            return math.inf, None, (f"beam {label!r} has {len(planes)} light plane in the calibration; two or more "
                                    "are needed to measure it")
        per_plane = []
        for plane in planes:
            cands = [c for c in candidates[plane.name] if used.isdisjoint(c.pieces)]
            if not cands:
                return math.inf, None, f"stripe of plane {plane.name} not found"
            per_plane.append(cands)
        combos = [combo for combo in itertools.product(*per_plane)
                  if len({i for c in combo for i in c.pieces}) == sum(len(c.pieces) for c in combo)
                  and max(c.radius_mm for c in combo) <= 1.6 * min(c.radius_mm for c in combo)]
        names = ", ".join(p.name for p in planes)
        if not combos:
            return math.inf, None, f"no stripes on planes {names} that fit one cylinder"
        if len(combos) == 1:
            return 0.0, combos[0], None
        best_score, best = min(((self._quick_rms(c), c) for c in combos), key=lambda sc: sc[0])
        radius = self.radius_mm or float(np.mean([c.radius_mm for c in best]))
        if not best_score <= self.max_rms_fraction * radius:
            return math.inf, None, f"stripes on planes {names} do not fit one cylinder (rms {best_score:.2f} mm)"
        return best_score, best, None

    def _quick_rms(self, combo: tuple[_Candidate, ...]) -> float:
        """RMS of a few-step cylinder fit to a subsample of the candidates' points."""
        pts = np.concatenate([c.points_mm[:: max(1, len(c.points_mm) // 24)] for c in combo])
        centres = np.array([c.centre_mm for c in combo])
        direction = centres[-1] - centres[0]
        if not np.linalg.norm(direction) > 0:
            return math.inf
        radius = self.radius_mm or float(np.mean([c.radius_mm for c in combo]))
        fit = fit_cylinder(pts, centres.mean(axis=0), direction, radius,
                           radius_fixed=self.radius_mm is not None, iterations=6)
        return fit.rms_mm if np.isfinite(fit.rms_mm) else math.inf

    def _recentre(self, parts: list[PlaneStripe], point_mm: np.ndarray, direction: np.ndarray,
                  image: np.ndarray, dark: np.ndarray | None) -> list[PlaneStripe]:
        """Re-centre stripes along the image of the beam's generator lines.

        The slab of light is symmetric about its plane along each generator (the line on
        the surface parallel to the axis, where the surface normal is constant), so its
        image profile is symmetric along the image of that line, not along the stripe's
        normal. Centring along the normal pulls the points toward the stripe's centre of
        curvature by about ``curvature * (half-width * sin(angle))^2 / 2``: 0.5 mm on the
        thesis rig's 5 mm stripes.

        Each point also gets the weight of its radial residual in the cylinder fit: the
        inverse of its variance, ``(peak / s)^2`` up to a common factor, where ``peak`` is
        its profile's height above the baseline (a centroid's error scales with noise over
        signal) and ``s`` the radial residual's change per pixel of image shift along the
        generator (from the triangulation, about the starting axis ``point_mm, direction``).
        """
        cam = self.calibration.camera
        x = np.concatenate([p.points_mm for p in parts])
        # The generator's image direction at each point: the lens applied to the change of
        # (x/z, y/z) along the axis direction.
        xy = x[:, :2] / x[:, 2:]
        gens = cam.image_shift(xy, (direction[:2] - xy * direction[2]) / x[:, 2:])
        px_per_mm = np.linalg.norm(gens, axis=1)  # along the generator
        gens /= px_per_mm[:, None]
        counts = np.cumsum([len(p.points_mm) for p in parts])[:-1]
        centres, peaks, dirs, cosines, skews = [], [], [], [], []
        for part, gen, scale in zip(parts, np.split(gens, counts), np.split(px_per_mm, counts)):
            stripe = part.stripe
            cos = max(0.4, median(np.abs(np.einsum("ij,ij->i", gen, stripe.normal_px))))
            cosines.append(cos)
            # The profile along the generator spans the stripe's width over cos; reach past
            # it on both sides so that the baseline is taken off the stripe.
            half = (1.5 * stripe.width_px + 1.0) / cos
            x0, y0 = stripe.bbox[:2]
            roi, seen = centring_signal(image, dark, stripe.bbox, 0.25 * self.stripe_params.max_width_px)
            centre_px, widths, peak, skew, moved = centroid_along(roi, stripe.centre_px - (x0, y0), gen, half,
                                                                  albedo=dark is None, albedo_image=seen)
            # Near the stripe's ends (and a broken stripe's gaps) the sampled profile runs
            # off the stripe: drop them.
            reach = half * math.sqrt(1 - cos * cos) + 1.0
            keep = _away_from_ends(stripe.centre_px, reach, gap_px=max(3.0, reach))
            centres.append(centre_px[keep] + (x0, y0))
            peaks.append(peak[keep])
            dirs.append(gen[keep])
            # The stripe shifted as a whole by its profiles' mean skew, by what dividing by the
            # albedo moved its points (the ends it was read at need not be what lies under the
            # stripe, so it may be off by as much: its RMS) and by texture's common slope.
            skews.append(math.hypot(np.mean(skew[keep]), math.sqrt(np.mean(moved[keep] ** 2)),
                                    _texture_shift_px(part.points_mm[keep], peak[keep], widths[keep], scale[keep]))
                         if keep.any() else 0.0)
        step_px = 0.5
        centre_px, peak, gen = np.concatenate(centres), np.concatenate(peaks), np.concatenate(dirs)
        xy = cam.undistort(centre_px)
        xy_moved = cam.undistort_shift(xy, step_px * gen)
        bounds = np.cumsum([len(c) for c in centres])[:-1]
        points = np.concatenate([p.plane.triangulate(q) for p, q in zip(parts, np.split(xy, bounds))])
        moved = np.concatenate([p.plane.triangulate(q) for p, q in zip(parts, np.split(xy_moved, bounds))])
        radial = points - point_mm
        radial -= np.outer(radial @ direction, direction)
        radial /= np.linalg.norm(radial, axis=1, keepdims=True)
        s = np.einsum("ij,ij->i", moved - points, radial) / step_px
        with np.errstate(divide="ignore", invalid="ignore"):
            weights = (peak / s) ** 2
        ok = np.isfinite(weights) & (peak > 0) & ~np.isnan(points[:, 0])
        out = []
        for part, p, c, w, k, sp, g, pk, cos, skew in zip(
                parts, *(np.split(a, bounds) for a in (points, centre_px, weights, ok, s, gen, peak)), cosines, skews):
            blur = None if self.radius_mm is not None else np.array([
                self._blur_bias_mm(part.stripe, c[k], np.abs(sp[k]), cos),
                _blur_slope_px(c[k], g[k], pk[k], (part.stripe.width_px / 2.355) ** 2) * sp[k]])
            out.append(replace(part, points_mm=p[k], centre_px=c[k], weights=w[k], blur_mm=blur,
                               skew_mm=skew * sp[k]))
        return out

    @staticmethod
    def _bias_patterns(parts: list[PlaneStripe]) -> np.ndarray:
        """The systematic errors the fit's covariance takes in, one row each (K, N): each
        stripe shifted alone (``PlaneStripe.skew_mm``), and with the radius free blur's
        patterns over all of them (``PlaneStripe.blur_mm``)."""
        sizes = [len(p.points_mm) for p in parts]
        rows = []
        for k, part in enumerate(parts):
            row = np.zeros(sum(sizes))
            row[sum(sizes[:k]):sum(sizes[:k + 1])] = part.skew_mm
            rows.append(row)
        if parts[0].blur_mm is not None:
            rows.extend(np.concatenate([p.blur_mm for p in parts], axis=1))
        return np.array(rows)

    @staticmethod
    def _blur_bias_mm(stripe: Stripe, centre_px: np.ndarray, mm_per_px: np.ndarray, cos: float) -> np.ndarray:
        """What blur may do to each point of a curved stripe, as a radial offset, mm.

        Blurred by a point-spread function of variance ``sigma^2``, a curved line's centre
        moves toward its centre of curvature by about ``kappa sigma^2 / 2`` (``kappa`` its
        local curvature in the image: largest toward a beam's limbs), always to the same
        side: a pattern the cylinder fit takes for a deeper axis or a larger radius, and
        its residuals never show. The stripe's width across, taken all as blur
        (``sigma = FWHM / 2.355``), bounds it; along the generator the shift is that over
        ``cos``, and ``mm_per_px`` (the radial residual's change per pixel there) carries
        it into millimetres.
        """
        n = len(centre_px)
        if n < 8 or not np.isfinite(stripe.width_px):
            return np.zeros(n)
        # The local curvature: the stripe as a cubic across its principal direction.
        mean = centre_px.mean(axis=0)
        vx, vy = cv2.fitLine(centre_px.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()[:2]
        along = (centre_px - mean) @ (vx, vy)
        across = (centre_px - mean) @ (-vy, vx)
        c = np.polyfit(along, across, 3)
        d1 = np.polyval(np.polyder(c, 1), along)
        d2 = np.polyval(np.polyder(c, 2), along)
        kappa = np.abs(d2) / (1 + d1 * d1) ** 1.5
        sigma2 = (stripe.width_px / 2.355) ** 2
        return 0.5 * sigma2 * kappa / cos * mm_per_px

    def _measure_beam(self, label: str, combo: tuple[_Candidate, ...], stripes: list[Stripe],
                      image: np.ndarray, dark: np.ndarray | None) -> BeamMeasurement:
        planes = self.calibration.planes_of(label)
        if self.method == "corners":
            return self._corners_beam(label, combo, stripes, image, dark)
        parts = [PlaneStripe(plane, c.stripe, c.points_mm, c.stripe.centre_px, None, None)
                 for plane, c in zip(planes, combo)]
        # Start from the line through the stripes' circle centres (each a circle fitted in
        # its light plane, see ``_candidates``).
        r0 = self.radius_mm or float(np.mean([c.radius_mm for c in combo]))
        centres = np.array([c.centre_mm for c in combo])
        d0, p0 = unit(centres[-1] - centres[0]), centres.mean(axis=0)
        fixed = self.radius_mm is not None
        parts = self._recentre(parts, p0, d0, image, dark)
        short = next((p for p in parts if len(p.points_mm) < self.stripe_params.min_points), None)
        if short is not None:
            return BeamMeasurement(label, False, self.method, stripes=tuple(parts), reason=(
                f"stripe of plane {short.plane.name} too short to measure ({len(short.points_mm)} points "
                f"once its ends are dropped)"))
        fit = fit_cylinder(np.concatenate([p.points_mm for p in parts]), p0, d0, r0, radius_fixed=fixed,
                           weights=np.concatenate([p.weights for p in parts]), runs=np.repeat(np.arange(len(parts)), [len(p.points_mm) for p in parts]),
                           # Free, the radius takes up a stripe's common offset (the radius and
                           # the depth trade off on an arc seen from the front) and blur's bias
                           # grows many times; given, it stays a bias of its own size.
                           bias_mm=self._bias_patterns(parts))
        if not fit.rms_mm <= self.max_rms_fraction * fit.radius_mm:
            names = ", ".join(p.name for p in planes)
            return BeamMeasurement(label, False, self.method, stripes=tuple(parts), reason=(
                f"stripes on planes {names} do not fit one cylinder (rms {fit.rms_mm:.2f} mm)"))
        why = plausibility(fit, parts, self.radius_mm, max_tilt_deg=self.max_tilt_deg,
                           radius_tolerance=self.radius_tolerance)
        if why is not None:
            return BeamMeasurement(label, False, self.method, stripes=tuple(parts), reason=why)
        axis_points = np.array([line_plane_intersection(fit.point_mm, fit.direction, p.normal, p.offset_mm)
                                for p in planes])
        at_planes = fit.sigma_at_mm(axis_points)
        sigma_points = float(at_planes.max())
        if fit.direction_sigma_deg > self.max_direction_sigma_deg or sigma_points > self.max_position_sigma_mm:
            hint = "give the beams' radius?" if not fixed else "dirt or texture on the stripes?"
            if fixed and dark is None:  # a dark frame shows the albedo under the stripes
                hint += " In room light a dark frame divides it out (measure --dark, [camera] background_subtraction)."
            return BeamMeasurement(label, False, self.method, stripes=tuple(parts), fit=fit, reason=(
                f"too uncertain to act on: direction sigma {fit.direction_sigma_deg:.3f} deg "
                f"(at most {self.max_direction_sigma_deg:g}), axis sigma {sigma_points:.2f} mm at the planes "
                f"(at most {self.max_position_sigma_mm:g}); {hint}"))
        direction = fit.direction if (axis_points[-1] - axis_points[0]) @ fit.direction >= 0 else -fit.direction
        return BeamMeasurement(
            label, True, self.method, direction=direction, axis_points_mm=axis_points,
            radius_mm=fit.radius_mm, rms_mm=fit.rms_mm, direction_sigma_deg=fit.direction_sigma_deg,
            position_sigma_mm=fit.position_sigma_mm, axis_points_sigma_mm=at_planes, stripes=tuple(parts), fit=fit)

    def _corners_beam(self, label: str, combo: tuple[_Candidate, ...], stripes: list[Stripe],
                      image: np.ndarray, dark: np.ndarray | None) -> BeamMeasurement:
        """The 1988 method: each stripe's corner point, triangulated; the line through them."""
        planes = self.calibration.planes_of(label)
        cam = self.calibration.camera
        found = [find_corners(stripe_contour(image, dark, cand.stripe)) for cand in combo]
        centres = [c.centre_px[None, :] if c is not None else np.zeros((0, 2)) for c in found]
        parts = []
        for plane, cand, corners, xy in zip(planes, combo, found, _undistort_each(cam, centres)):
            stripe = cand.stripe
            corner_point = plane.triangulate(xy)[0] if len(xy) else None
            if corner_point is not None and np.isnan(corner_point).any():
                corner_point = None
            parts.append(PlaneStripe(plane, stripe, cand.points_mm, stripe.centre_px, corners, corner_point))
        missing = next((p.plane.name for p in parts if p.corner_point_mm is None), None)
        if missing is not None:
            return BeamMeasurement(label, False, self.method, reason=f"corners of the stripe of plane {missing} not found",
                                   stripes=tuple(parts))
        pts = np.array([p.corner_point_mm for p in parts])
        # The thesis' radius: half the stripe's end-to-end chord, triangulated.
        halves = []
        for p in parts:
            ends = p.plane.triangulate(cam.undistort(p.corners.pair_midpoints_px))
            halves.append(0.5 * float(np.linalg.norm(ends[1] - ends[0])))
        return BeamMeasurement(
            label, True, self.method, direction=unit(pts[-1] - pts[0]), axis_points_mm=pts,
            radius_mm=float(np.mean(halves)), stripes=tuple(parts))
