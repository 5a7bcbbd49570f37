"""Stripes centred along the images of a beam's generators, and followed past their ends.

``recentre`` centres each stripe of a beam along the image of the generator through each
point (the light slab is symmetric along a generator, not along the stripe's normal),
weighs each point by its own variance and bounds what texture, glints and blur may do to
them (``vision.bias``); ``follow`` takes a fitted cylinder's stripes on past where the
detector lost them. ``vision.measure``'s ``Pipeline`` runs both.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from vision.axis import CylinderFit
from vision.bias import (BLUR_LEFT, BLUR_UNDONE_PX2, away_from_gaps, blur_curve_px, blur_slope_px, blur_var_bound,
                         glint_lobes, texture_shift_px)
from vision.geometry import median, perpendicular_basis, silhouette_distance_px
from vision.results import PlaneStripe
from vision.profiles import Centred, centroid_along
from vision.stripes import RoomLight, Stripe, centring_signal, room_light_along

# A stripe is followed past its detected ends along the fitted cylinder (``follow``)
# while its profiles' peaks keep at least this share of its median peak, ...
FOLLOW_LIGHT = 0.3
# ... their centres lie within this of where the cylinder puts them, px, ...
FOLLOW_MOVE_PX = 1.0
# ... and this far from the cylinder's silhouette, px (nearer, its light is cut by it).
FOLLOW_CLEAR_PX = 2.0
FOLLOW_MAX_PX = 40.0  # at most this far past each end, px of image arc
MIN_LEFT = 12  # a glint's lobe is left out of a stripe where this many points or more stay
MIN_COS = 0.4  # a stripe's profile along the generator at most 1 / MIN_COS times its width across


def recentre(parts: list[PlaneStripe], point_mm: np.ndarray, direction: np.ndarray, image: np.ndarray,
         dark: np.ndarray | None, *, camera, max_width_px: float, radius_given: bool) -> list[PlaneStripe]:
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
    cam = camera
    gens, px_per_mm = _generators(cam, np.concatenate([p.points_mm for p in parts]), direction)
    counts = np.cumsum([len(p.points_mm) for p in parts])[:-1]
    # Blur's patterns with the radius free, and with it given where the planes' sheets are
    # known (the whole width taken as blur is many times it on a sharp image: with the
    # radius given it took a frame of the simulated station past the tolerances' sigma).
    with_blur = not radius_given or all(p.plane.sheet_mm is not None for p in parts)
    centres, peaks, dirs, skews, blurs, shifts, undone = [], [], [], [], [], [], []
    for part, gen, scale in zip(parts, np.split(gens, counts), np.split(px_per_mm, counts)):
        stripe = part.stripe
        cos, half = _profile(stripe, gen)
        x0, y0 = stripe.bbox[:2]
        roi, room = centring_signal(image, dark, stripe.bbox, 0.25 * max_width_px)
        # Near a broken stripe's gaps the sampled profile runs off the piece: drop them.
        reach = half * math.sqrt(1 - cos * cos) + 1.0
        keep = away_from_gaps(stripe.centre_px, reach, gap_px=max(3.0, reach))
        (centre_px, widths, peak, skew, moved, spread), texture, keep = _centred(
            part, roi, room, stripe.centre_px - (x0, y0), gen, half, keep, scale, dark is None)
        centres.append(centre_px[keep] + (x0, y0))
        peaks.append(peak[keep])
        dirs.append(gen[keep])
        sheet_cos = abs(float(part.plane.normal @ direction))
        blurs.append(blur_var_bound(stripe.width_px, part.plane.sheet_lower_mm, spread[keep], scale[keep],
                                    sheet_cos, cos))
        # Blur's shifts on a curved stripe and where its light changes along it, per unit of
        # the blur's variance (both are linear in it). With the sheet measured, that variance
        # is estimated, not only bounded: where it is well over a sensor's own
        # (``BLUR_UNDONE_PX2``), the shifts are undone (``BLUR_LEFT`` of them is bounded).
        estimate = (math.nan if part.plane.sheet_mm is None else
                    blur_var_bound(stripe.width_px, part.plane.sheet_mm, spread[keep], scale[keep], sheet_cos, cos))
        undone.append(estimate >= BLUR_UNDONE_PX2)
        c, g = centres[-1], dirs[-1]
        shifts.append(np.stack([blur_curve_px(c, g, cos, 1.0), blur_slope_px(c, g, peaks[-1], 1.0)])
                      if with_blur or undone[-1] else None)
        if undone[-1]:
            centres[-1] = c - (estimate * shifts[-1].sum(axis=0))[:, None] * g
        # The stripe shifted as a whole by its profiles' mean skew (what of it their noise
        # does not explain), by what dividing by the albedo its ends showed moved its points
        # (those ends need not be what lies under the stripe, so it may be off by as much:
        # its RMS) and by texture's common slope.
        skews.append(math.hypot(_mean_beyond_noise(skew[keep]), math.sqrt(np.mean(moved[keep] ** 2)), texture)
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
    for part, p, c, w, k, sp, skew, var, shift, u in zip(
            parts, *(np.split(a, bounds) for a in (points, centre_px, weights, ok, s)), skews, blurs, shifts, undone):
        size = (BLUR_LEFT if u else 1.0) * (var if np.isfinite(var) else 0.0)
        blur = None if not with_blur else size * shift[:, k] * sp[k]
        out.append(replace(part, points_mm=p[k], centre_px=c[k], weights=w[k], blur_mm=blur,
                           skew_mm=skew * sp[k]))
    return out


def follow(parts: list[PlaneStripe], fit: CylinderFit, image: np.ndarray, dark: np.ndarray | None, *, camera,
       max_width_px: float) -> list[PlaneStripe] | None:
    """The stripes followed past their detected ends along the fitted cylinder, or None
    where none goes further.

    The detector loses a stripe's ends: where it fades toward the projector's grazing
    light, and where it turns along the silhouette, within a few pixels of which its
    ridge is no longer line-like. Those next to the silhouette tell the most of the axis
    (there a shift along the generator moves the point across the line of sight). The
    fitted cylinder puts each stripe's curve there (``_curve_past``); it is centred along
    the generator as the rest, and kept from each end on while its light holds
    (``FOLLOW_LIGHT``) and its centres stay on the curve (``FOLLOW_MOVE_PX``).
    """
    cam = camera
    d = fit.direction
    h, w = image.shape
    out, grown = [], False
    for part in parts:
        stripe, plane = part.stripe, part.plane
        ahead = [_curve_past(part, end, fit, cam, (h, w)) for end in (0, -1)]
        candidates = np.concatenate(ahead)
        if not len(candidates):
            out.append(part)
            continue
        reach = (1.5 * stripe.width_px + 1.0) / MIN_COS + 2.0  # the longest profile's half, and a margin
        x0, y0, x1, y1 = stripe.bbox
        lo, hi = candidates.min(axis=0) - reach, candidates.max(axis=0) + reach
        bbox = (max(0, min(x0, int(lo[0]))), max(0, min(y0, int(lo[1]))),
                min(w, max(x1, int(hi[0]) + 1)), min(h, max(y1, int(hi[1]) + 1)))
        roi, room = centring_signal(image, dark, bbox, 0.25 * max_width_px)
        pts_px = np.concatenate([stripe.centre_px, candidates])
        gen = _generators(cam, plane.triangulate(cam.undistort(pts_px)), d)[0]
        n = len(stripe.centre_px)
        centred = centroid_along(roi, pts_px - bbox[:2], gen, _profile(stripe, gen[:n])[1], skews=False,
                                 albedo_image=room.fine if room is not None and room.textured else None)
        holds = ((centred.peaks >= FOLLOW_LIGHT * median(centred.peaks[:n]))
                 & (np.linalg.norm(centred.points_px + bbox[:2] - pts_px, axis=1) <= FOLLOW_MOVE_PX))
        k0 = _leading(holds[n:n + len(ahead[0])])
        k1 = _leading(holds[n + len(ahead[0]):])
        if k0 == 0 and k1 == 0:
            out.append(part)
            continue
        grown = True
        before, after = ahead[0][:k0][::-1], ahead[1][:k1]
        centre = np.concatenate([before, stripe.centre_px, after])
        tangent = np.gradient(centre, axis=0)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        normal[k0:k0 + n] = stripe.normal_px
        peaks = centred.peaks[n:]
        peak = np.concatenate([peaks[:k0][::-1], stripe.peak, peaks[len(ahead[0]):len(ahead[0]) + k1]])
        longer = replace(stripe, centre_px=centre, normal_px=normal, peak=peak, bbox=bbox)
        out.append(replace(part, stripe=longer, centre_px=centre, points_mm=plane.triangulate(cam.undistort(centre))))
    return out if grown else None


def _curve_past(part: PlaneStripe, end: int, fit: CylinderFit, camera, shape: tuple[int, int]) -> np.ndarray:
    """Where the fitted cylinder puts a stripe past one of its ends (``end`` 0 or -1):
    its light plane's ellipse on the cylinder, a pixel of image arc apart, up to
    ``FOLLOW_MAX_PX``, on the side the camera sees, in the image and ``FOLLOW_CLEAR_PX``
    or more from the cylinder's silhouette. (M, 2) distorted pixels, nearest the end first."""
    cam, plane, d = camera, part.plane, fit.direction
    e1, e2 = perpendicular_basis(d)
    h, w = shape
    inner = min(4, len(part.points_mm) - 1) if end == 0 else max(-5, -len(part.points_mm))
    q = part.points_mm[[end, inner]] - fit.point_mm
    phi = np.arctan2(q @ e2, q @ e1)
    # Steps of 0.2 deg (under a pixel of arc on the stations' beams) up to 60 deg on.
    step = math.copysign(math.radians(0.2), math.remainder(float(phi[0] - phi[1]), 2 * math.pi))
    angles = phi[0] + step * np.arange(1, 301)
    radial = np.outer(np.cos(angles), e1) + np.outer(np.sin(angles), e2)
    on = fit.point_mm + fit.radius_mm * radial
    pts = on + ((plane.offset_mm - on @ plane.normal) / (plane.normal @ d))[:, None] * d
    uv = cam.project(pts)
    good = ((np.einsum("ij,ij->i", radial, -pts) > 0)
            & (silhouette_distance_px(cam, fit.point_mm, d, fit.radius_mm, uv) > FOLLOW_CLEAR_PX)
            & (uv[:, 0] >= 2) & (uv[:, 1] >= 2) & (uv[:, 0] < w - 3) & (uv[:, 1] < h - 3))
    uv = np.concatenate([part.stripe.centre_px[[end]], uv[:_leading(good)]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])
    return uv[np.unique(np.searchsorted(arc, np.arange(1.0, min(arc[-1], FOLLOW_MAX_PX) + 1e-9)))]


def _centred(part: PlaneStripe, roi: np.ndarray, room: RoomLight | None, start_px: np.ndarray, gen: np.ndarray,
             half_px: float, keep: np.ndarray, px_per_mm: np.ndarray, lit_only: bool
             ) -> tuple[Centred, float, np.ndarray]:
    """A stripe centred along the generator (``centroid_along``), divided by its albedo
    where a dark frame shows it, how far texture may move it as a whole, px
    (``texture_shift_px``), and which of the points ``keep`` stay: all but a glint's lobe
    (``glint_lobes``), where enough are left without it (``MIN_LEFT``).

    The albedo's variation along the stripe is read from the stripe's peaks, and where
    a dark frame shows the surface in room light, from that light too: the peaks vary
    with all of the stripe's light (a projector's glint too: what is left of it once its
    lobe is out), the room's light with the albedo (and the room's own glints). A finely
    textured stripe is divided by the room's light as the dark frame shows it
    (``RoomLight.fine``). Else, where that light varies along the stripe at least half as
    much as its peaks do, their variation is the albedo's (a slow texture, which the fine
    test misses): the stripe is divided by the room's light smoothed (``RoomLight.smooth``:
    slow changes kept, and on a plain surface no noise added). What is left is bounded by
    the lesser of the two views. Where the peaks vary far more (a glint), the stripe is not
    divided (dividing by the room's own glint would move it) and the room's light bounds
    its albedo. The texture bound is read on the points that stay.
    """
    def bound(light: np.ndarray, c: Centred) -> float:
        return texture_shift_px(part.points_mm[keep], light, c.widths_px[keep], px_per_mm[keep])

    divided = room is not None and room.textured
    centred = centroid_along(roi, start_px, gen, half_px, albedo=lit_only,
                             albedo_image=room.fine if divided else None)
    if not keep.any():
        return centred, 0.0, keep
    light = None if room is None else room_light_along(room.fine, centred.points_px[keep])
    lobe = glint_lobes(centred.points_px[keep], centred.peaks[keep], light)
    if lobe.any() and (~lobe).sum() >= MIN_LEFT:
        keep = keep.copy()
        keep[np.nonzero(keep)[0][lobe]] = False
        light = None if light is None else light[~lobe]
    peaks = bound(centred.peaks[keep], centred)
    if light is None:
        return centred, peaks, keep
    seen = bound(light, centred)
    if not divided and 0 < seen and peaks <= 2 * seen:
        centred, divided = centroid_along(roi, start_px, gen, half_px, albedo_image=room.smooth), True
        peaks = bound(centred.peaks[keep], centred)
    return centred, min(peaks, seen) if divided else seen, keep


def _generators(camera, points_mm: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The image of the generator through each point: its unit direction (the lens applied
    to the change of ``(x/z, y/z)`` along the axis direction) and the image's pixels per mm
    along it."""
    xy = points_mm[:, :2] / points_mm[:, 2:]
    gens = camera.image_shift(xy, (direction[:2] - xy * direction[2]) / points_mm[:, 2:])
    px_per_mm = np.linalg.norm(gens, axis=1)
    return gens / px_per_mm[:, None], px_per_mm


def _profile(stripe: Stripe, gen: np.ndarray) -> tuple[float, float]:
    """A stripe's profiles along the generator: the cosine of the generator with the
    stripe's normal (their median, at least ``MIN_COS``), and the profiles' half-length,
    px: the stripe's width over that cosine, and a reach past it on both sides so that the
    baseline is taken off the stripe."""
    cos = max(MIN_COS, median(np.abs(np.einsum("ij,ij->i", gen, stripe.normal_px))))
    return cos, (1.5 * stripe.width_px + 1.0) / cos


def _mean_beyond_noise(values: np.ndarray) -> float:
    """How far the values' mean is off zero beyond what their own scatter explains: the
    root of its square less the square's expectation under that scatter alone (its variance
    over their number; neighbours' correlated errors make it larger, so less is taken off
    than their scatter would put there), never below zero. Faint stripes' skews are mostly
    their noise, which the fit's scatter already carries."""
    n = len(values)
    if n < 2:
        return abs(float(values.mean())) if n else 0.0
    mean = float(values.mean())
    return math.sqrt(max(0.0, mean * mean - float(values.var(ddof=1)) / n))


def _leading(mask: np.ndarray) -> int:
    """How many of ``mask``'s first elements are true, one after another."""
    return len(mask) if mask.all() else int(np.argmin(mask))
