"""What may bias a stripe's centre without its residuals showing it, as bounds the cylinder
fit's covariance takes in (``fit_cylinder``'s ``bias_mm``): blur on a curved stripe
(``blur_curve_px``) and where its light changes along it (``blur_slope_px``), texture under it
(``texture_shift_px``), a glint's lobe (``glint_lobes``: left out), and a broken stripe's
gaps where its profiles are cut (``away_from_gaps``); ``bias_patterns`` gathers them per beam."""

from __future__ import annotations

import math

import cv2
import numpy as np

from vision.axis import variogram_model
from vision.geometry import median
from vision.results import PlaneStripe


def arc_length(points: np.ndarray) -> np.ndarray:
    """The length along a polyline (N, D) from its first point to each of its points, (N,)."""
    arc = np.zeros(len(points))
    np.cumsum(np.sqrt((np.diff(points, axis=0) ** 2).sum(axis=1)), out=arc[1:])
    return arc


def away_from_gaps(centre_px: np.ndarray, reach_px: float, gap_px: float = 3.0) -> np.ndarray:
    """Which points of a stripe (in order along it) lie at least ``reach_px`` along it from
    any gap (consecutive points more than ``gap_px`` apart), where the profile along the
    generator runs off the piece into what breaks the stripe (an occluder, dirt, a shadow).
    Not from the stripe's own two ends: there the stripe ends where the surface turns away
    from the camera or the projector, along a generator, and a profile along the generator
    stays on the lit surface; and the points near the silhouette are the ones that tell the
    axis most (``app/bench/bound.py``)."""
    step = np.sqrt((np.diff(centre_px, axis=0) ** 2).sum(axis=1))
    gap = step > gap_px
    if not gap.any():  # one piece: the common case
        return np.ones(len(centre_px), bool)
    arc = np.zeros(len(centre_px))
    piece = np.concatenate([[0], np.cumsum(gap)])
    np.cumsum(np.where(gap, 0.0, step), out=arc[1:])
    first = np.searchsorted(piece, piece, side="left")
    last = np.searchsorted(piece, piece, side="right") - 1
    return (((piece == 0) | (arc - arc[first] >= reach_px))
            & ((piece == piece[-1]) | (arc[last] - arc >= reach_px)))


BLUR_LEFT = 0.6  # of blur's foreseen shifts along the generator, what may be left once they are undone
# They are undone where the blur's variance is at least this, px^2: six times a sensor's own
# (``PIXEL_VAR_PX``). On sharp frames the estimate is mostly its own scatter, and undoing
# what it foresaw took the thesis set's axis error from 0.103 to 0.113 mm (mean).
BLUR_UNDONE_PX2 = 0.5


def blur_slope_px(centre_px: np.ndarray, gen: np.ndarray, peak: np.ndarray, blur_var_px: float,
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
    ``blur_var_px`` bounds it (``blur_var_bound``). Where the light sheet's thickness was
    measured, that is an estimate (0.81-1.12 of the true variance on renders), and where it
    is at least ``BLUR_UNDONE_PX2``, ``vision.centring.recentre`` undoes the shift so
    foreseen (with ``blur_curve_px``'s); the bias left is bounded by ``BLUR_LEFT`` of it
    (the true shift was 0.9-1.3 times the product, the variance read 0.81-1.12 of the
    truth: what is left lies within -0.2 and +0.6 of the shift undone).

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
    arc = arc_length(centre_px)
    log_peak = np.log(np.maximum(peak.astype(np.float64), 1e-3))
    idx = np.arange(n)
    ahead, behind = np.minimum(idx + span, n - 1), np.maximum(idx - span, 0)
    du = arc[ahead] - arc[behind]
    slope = np.where(du > 0, (log_peak[ahead] - log_peak[behind]) / np.where(du > 0, du, 1.0), 0.0)
    tangent = centre_px[ahead] - centre_px[behind]
    tangent /= np.maximum(np.sqrt((tangent ** 2).sum(axis=1, keepdims=True)), 1e-9)
    return blur_var_px * np.einsum("ij,ij->i", gen, tangent) * slope


def texture_shift_px(points_mm: np.ndarray, light: np.ndarray, width_px: np.ndarray, px_per_mm: np.ndarray
                     ) -> float:
    """How far texture on the surface may move a stripe's centre as a whole, px along the
    generator (one standard deviation).

    The stripe's light is scaled by the surface's albedo: a slope ``b`` of its logarithm
    (per mm) across the stripe moves each profile's centroid by ``b`` times the profile's
    variance, and the fit never sees the part common to the whole stripe (it moves the axis
    instead; with a slow texture that part is most of it). Texture is as rough along the
    stripe as across it, so the albedo along the stripe tells: its logarithm, less a smooth
    trend (the light's fall-off toward the limbs), is the sensor's white noise plus texture
    of variance ``c`` correlated over ``l`` mm (``variogram_model``). Its slopes are about
    ``sqrt(c) / l``, weighted by ``l^2 / (l^2 + w^2)`` (texture finer than the profile's
    width ``w`` averages out within it, and the correlation that neighbouring profiles'
    shared pixels give their noise is that fine), and their mean over the stripe's
    ``n (1 - rho) / (1 + rho)`` independent stretches is what moves it as a whole.

    The albedo along the stripe is seen in the stripe's own light, its profiles' peaks, and
    where a dark frame shows the surface, in the room's light (``room_light_along``); which
    view tells what is ``vision.centring._centred``'s (a projector's glint is in the peaks, not in
    the room's light). Where the albedo was divided out (``centroid_along``) the peaks bound
    what is left.

    Args:
        points_mm: (N, 3) the stripe's points, in order along it.
        light: (N,) the albedo's view at them: its profiles' peaks above their baselines, or
            the room's light on the surface there.
        width_px: (N,) the profiles' widths at half the peak, px along the generator.
        px_per_mm: (N,) the image's scale along the generator at each point.
    """
    ok = light > 0
    if not ok.all():
        points_mm, light, width_px, px_per_mm = points_mm[ok], light[ok], width_px[ok], px_per_mm[ok]
    n = len(light)
    if n < 12:
        return 0.0
    arc = arc_length(points_mm)
    residual = _less_trend(arc / max(arc[-1], 1e-9), np.log(light.astype(np.float64)), np.ones(n, bool))
    if residual is None:
        return 0.0
    _, c, rho = variogram_model(residual)
    if not (c > 0 and 0 < rho < 1):
        return 0.0
    corr_mm = -(arc[-1] / (n - 1)) / math.log(rho)
    variance_px = (median(width_px) / 2.355) ** 2
    scale = float(px_per_mm.mean())
    slope_per_mm = (math.sqrt(c) / corr_mm * corr_mm ** 2 / (corr_mm ** 2 + variance_px / scale ** 2)
                    / math.sqrt(max(1.0, n * (1 - rho) / (1 + rho))))
    return variance_px * slope_per_mm / scale


def _less_trend(t: np.ndarray, y: np.ndarray, use: np.ndarray) -> np.ndarray | None:
    """``y`` less its quadratic trend in ``t`` (in [0, 1]: well conditioned) fitted to the
    points ``use``, by the normal equations; None where they are singular."""
    tu, yu = (t, y) if use.all() else (t[use], y[use])
    t2 = tu * tu
    s0, s1, s2, s3, s4 = float(len(tu)), float(tu.sum()), float(t2.sum()), float(t2 @ tu), float(t2 @ t2)
    ok, coef = cv2.solve(np.array([[s4, s3, s2], [s3, s2, s1], [s2, s1, s0]]),
                         np.array([[t2 @ yu], [tu @ yu], [yu.sum()]]), flags=cv2.DECOMP_CHOLESKY)
    if not ok:
        return None
    a, b, c = coef.ravel()
    return y - (a * t * t + b * t + c)


GLINT_RATIO = 2.0  # a stretch of a stripe this many times brighter than its trend is a glint's lobe ...
GLINT_SHOULDER = GLINT_RATIO ** (1 / 3)  # ... with its shoulders, down to this many times it
TREND_ABOVE = 1.3  # a stripe's trend is fitted to the points at most this many times above it


def above_trend(centre_px: np.ndarray, light: np.ndarray) -> np.ndarray:
    """How far each point's light lies above the stripe's smooth trend, as the logarithm of
    their ratio (N,): the trend is a quadratic in the length along the stripe, fitted again
    to the points at most ``TREND_ABOVE`` times above it until they stay the same (so a
    bright stretch does not lift it). Zeros where too few points are left to fit one."""
    n = len(light)
    arc = arc_length(centre_px)
    t, y = arc / max(arc[-1], 1e-9), np.log(np.maximum(light.astype(np.float64), 1e-3))
    use = np.ones(n, bool)
    for _ in range(8):
        residual = _less_trend(t, y, use) if use.sum() >= 6 else None
        if residual is None:
            return np.zeros(n)
        below = residual < math.log(TREND_ABOVE)
        if (below == use).all():
            break
        use = below
    return residual


def glint_lobes(centre_px: np.ndarray, peaks: np.ndarray, room_light: np.ndarray | None = None) -> np.ndarray:
    """Which points of a stripe (in order along it) lie in a glint's lobe, (N,) bool.

    A shiny beam mirrors the projector into the camera where its normal halves the angle
    between them: a stretch of the stripe many times brighter than the rest (and often
    saturated). The lobe varies with the normal, along the stripe, but also a little with
    the position along the generator (the directions to the projector and the camera turn
    with it), so it tilts each profile there, always to the same side, and its centres move
    together: a bias the profiles' shape does not show and the texture bound, which takes
    the lobe's change along the stripe for texture's across it, overstates many times. Its
    points are left out: on the stress bench's shiny beams (three seeds, 72 fits) the
    direction's RMS error fell from 0.024 to 0.020 deg and the worst from 0.054 to 0.048,
    as their sigmas fell from 0.035 to 0.024 (docs/benchmarks-notes.md). A lobe lies where
    the normal faces between camera and projector, not near the silhouette, where the
    stripe tells the axis most.

    A lobe is a run of points ``GLINT_SHOULDER`` or more times above the stripe's trend
    (``above_trend``) holding one ``GLINT_RATIO`` or more times above it. Where a dark frame
    shows the room's light along the stripe (``room_light``), a run that the room's light
    follows point by point (its own excess over its trend leaves less than half of the
    peaks' mean square) is the albedo's, not a glint's, and stays.
    """
    n = len(peaks)
    if n < 12:
        return np.zeros(n, bool)
    excess = above_trend(centre_px, peaks)
    if not excess.max() > math.log(GLINT_RATIO):  # the common case: no lobe
        return np.zeros(n, bool)
    wide = excess > math.log(GLINT_SHOULDER)
    run = np.cumsum(np.diff(wide.astype(np.int8), prepend=0) == 1) * wide  # 0 off the runs
    holds = np.bincount(run, excess > math.log(GLINT_RATIO)) > 0
    holds[0] = False
    if room_light is not None and holds.any():
        albedo = above_trend(centre_px, room_light)
        left = np.bincount(run, (excess - albedo) ** 2)
        total = np.bincount(run, excess ** 2)
        holds &= ~(left < 0.5 * total)
    return holds[run]


def blur_curve_px(centre_px: np.ndarray, gen: np.ndarray, cos: float, blur_var_px: float) -> np.ndarray:
    """How far blur moves each centre of a curved stripe along the generator, px (signed,
    along ``gen``; zeros on fewer than 8 points).

    Blurred by a point-spread function of variance ``sigma^2`` (``blur_var_px``, or a bound
    of it: ``blur_var_bound``), a curved line's centre moves toward its centre of curvature
    by about ``kappa sigma^2 / 2`` (``kappa`` its local curvature in the image: largest
    toward a beam's limbs): a pattern the cylinder fit takes for a deeper axis or another
    radius, and its residuals never show. Along the generator the shift is that over
    ``cos``, to the side of the generator that faces the centre of curvature.
    """
    n = len(centre_px)
    if n < 8 or not np.isfinite(blur_var_px):
        return np.zeros(n)
    # The local curvature: the stripe as a cubic across its principal direction.
    mean = centre_px.mean(axis=0)
    vx, vy = cv2.fitLine(centre_px.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()[:2]
    along = (centre_px - mean) @ (vx, vy)
    across = (centre_px - mean) @ (-vy, vx)
    a3, a2, a1, _ = np.polyfit(along, across, 3)
    d1 = (3 * a3 * along + 2 * a2) * along + a1
    kappa = (6 * a3 * along + 2 * a2) / (1 + d1 * d1) ** 1.5  # signed: toward +across where it bends so
    # The centre of curvature lies along the curve's normal toward +across, ``(-d1, 1)`` in
    # the (along, across) frame, for kappa > 0: the generator's side of it.
    side = np.sign(gen @ np.array([-vy, vx]) - d1 * (gen @ np.array([vx, vy])))
    return 0.5 * blur_var_px * kappa * side / cos


PIXEL_VAR_PX = 1.0 / 12  # a pixel's own width, as a variance: the least blur a sensor has


def blur_var_bound(width_px: float, sheet_mm: float | None, spread_px2: np.ndarray, px_per_mm: np.ndarray,
                   sheet_cos: float, cos: float) -> float:
    """A bound of the blur's variance on one stripe, px^2 (across it).

    A stripe's spread is the light sheet's and the blur's together (variances add as they
    convolve). With the sheet's thickness from calibration (``LightPlane.sheet_lower_mm``,
    two sigmas thin), the blur is what the stripe's spread exceeds it by: along the
    generator the sheet spans ``px_per_mm * sheet / sheet_cos`` px (``sheet_cos`` the plane
    normal's cosine with the axis), and the spread there is the one across over ``cos^2``.
    Without it, the whole width is taken as blur (``sigma = FWHM / 2.355``). Never less than
    a pixel's own width. With the sheet, it is as much an estimate as a bound: on renders
    with 1.5 and 3 px of blur it read 0.81-1.12 of the true variance (the sheet's two
    sigmas are less than the spread's own scatter; docs/pipeline.md).

    Args:
        width_px: The stripe's width at half its peak, px across.
        sheet_mm: The sheet's standard deviation across its plane, mm, or None.
        spread_px2: (N,) the profiles' variances along the generator (``centroid_along``).
        px_per_mm: (N,) the image's pixels per mm along the generator there.
    """
    if sheet_mm is None:
        return (width_px / 2.355) ** 2 if np.isfinite(width_px) else math.nan
    excess = spread_px2 - (px_per_mm * sheet_mm / max(sheet_cos, 1e-6)) ** 2
    excess = excess[np.isfinite(excess)]
    return max(PIXEL_VAR_PX, cos * cos * median(excess)) if len(excess) else math.nan


def bias_patterns(parts: list[PlaneStripe]) -> np.ndarray:
    """The systematic errors the fit's covariance takes in, one row each (K, N): each
    stripe shifted alone (``PlaneStripe.skew_mm``), and blur's patterns over all of them
    where they were bounded (``PlaneStripe.blur_mm``)."""
    sizes = [len(p.points_mm) for p in parts]
    rows = []
    for k, part in enumerate(parts):
        row = np.zeros(sum(sizes))
        row[sum(sizes[:k]):sum(sizes[:k + 1])] = part.skew_mm
        rows.append(row)
    if parts[0].blur_mm is not None:
        rows.extend(np.concatenate([p.blur_mm for p in parts], axis=1))
    return np.array(rows)
