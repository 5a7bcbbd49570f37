"""A stripe's light sampled along given directions and centred there (``centroid_along``):
each profile's centre (its centroid, or where the noise governs, a fitted Gaussian's), its
width, peak and skew, its variance, and the surface's albedo divided out of it where room
light shows it. The detector (``vision.stripes``) centres its ridge points across the
stripe with it; the measurement (``vision.centring``) centres stripes along the beam's
generators.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from vision.geometry import median


def _grey_step(signal: np.ndarray) -> float:
    """The smallest step between the grey levels in an image (17 for 16 levels on 0..255)."""
    levels = np.unique(signal)
    gaps = np.diff(levels)
    return float(gaps.min()) if len(gaps) else 0.0


def _albedo_scale(prof: np.ndarray, steps: np.ndarray, signal: np.ndarray) -> np.ndarray | None:
    """The inverse of a textured surface's albedo across each profile (None on a plain one).

    In room light the baseline of a profile is the surface's albedo, lit by the room, and
    the stripe's light is scaled by the same albedo: its slope across the stripe moves the
    centroid (by the slope times the profile's variance), and dividing by it takes that off.
    Each end's albedo is read from its outer three samples. On a plain surface the ends
    differ by their noise only and the division would add it: it is made only where the
    ends' differences along the stripe vary more than twice what their noise (read from
    samples a pixel apart at the ends, and never less than the quantisation of the image
    ``signal``, its grey step squared over 12) would give.
    """
    left, right = prof[:, :3].sum(axis=1) / 3, prof[:, -3:].sum(axis=1) / 3
    if len(prof) < 8 or min(median(left), median(right)) < ALBEDO_MIN_LIGHT:
        return None
    noise2 = _sample_noise(prof) ** 2
    diff = right - left
    spread2 = (1.4826 * median(np.abs(diff - median(diff)))) ** 2

    def plain(noise2):  # 1.2: the variance of a difference of two 3-sample means
        return not spread2 > 4 * 1.2 * noise2

    if plain(noise2) or plain(_grey_step(signal) ** 2 / 12):  # the step only read when it may matter
        return None
    albedo = left[:, None] + (right - left)[:, None] * (steps - steps[1]) / (steps[-2] - steps[1])
    return np.where(np.minimum(left, right)[:, None] > ALBEDO_MIN_LIGHT,
                    albedo.mean(axis=1, keepdims=True) / np.maximum(albedo, 1e-3), 1.0)


ALBEDO_MIN_LIGHT = 8.0  # grey levels of room light on the surface below which albedo is not read


def centroid_along(signal: np.ndarray, points_px: np.ndarray, directions: np.ndarray,
                   half_width_px: float, *, albedo: bool = False, albedo_image: np.ndarray | None = None,
                   skews: bool = True) -> "Centred":
    """Re-centre points by the weighted centroid of the profile along given directions.

    The profile is sampled (bilinear) at half-pixel steps over ``+/- half_width_px``, a
    straight baseline through its two ends is removed (ambient light that varies across
    the stripe), and only the part above a quarter of the profile's peak is weighted (a
    measured compromise: half loses accuracy on stripes two pixels wide, none lets the
    noise in the wings in), so neighbouring light does not pull the centre.

    Args:
        signal: (H, W) float32 image the points' coordinates refer to.
        points_px: (N, 2) starting points.
        directions: (N, 2) unit sampling directions.
        half_width_px: Half-length of the sampled profile.

        albedo: Divide each profile by the surface's albedo read at its ends where the
            stripe is on a textured surface in room light (``_albedo_scale``).
        albedo_image: (H, W) float32 the surface lit by the room alone (a dark frame, see
            ``centring_signal``), or None: each profile is divided by it as sampled along
            the same line (normalised to its mean), the albedo seen under the stripe itself.
        skews: Find the profiles' skews (else zeros: the ridge tracer needs only the
            centres and widths, of every ridge point).

    Returns:
        ``Centred``: (N, 2) re-centred points, each moved along its own direction only,
        (N,) the profiles' widths at half their peak, px along the directions, (N,) their
        peaks above the baseline, (N,) how far each centroid lies from the middle of its
        profile's half-peak crossings, px (zero on a symmetric profile; a glint or a
        neighbour's light under the stripe moves the two apart), and (N,) what dividing by
        the albedo moved each centroid, px (zero where nothing was divided), and (N,) the
        profiles' variances, px^2 along the directions (``_spread``; with the skews only).
    """
    steps = np.arange(-half_width_px, half_width_px + 1e-9, 0.5, dtype=np.float32)
    sx = (points_px[:, 0:1] + steps[None, :] * directions[:, 0:1]).astype(np.float32)
    sy = (points_px[:, 1:2] + steps[None, :] * directions[:, 1:2]).astype(np.float32)
    prof = cv2.remap(signal, sx, sy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    base = prof[:, :1] + (prof[:, -1:] - prof[:, :1]) * (steps - steps[0]) / (steps[-1] - steps[0])
    scale = _albedo_scale(prof, steps, signal) if albedo else None
    if albedo_image is not None:
        seen = np.maximum(cv2.remap(albedo_image, sx, sy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
                          ALBEDO_MIN_LIGHT)
        scale = seen.mean(axis=1, keepdims=True) / seen
    plain = prof - base
    prof = plain if scale is None else plain * scale
    peak = prof.max(axis=1, keepdims=True)
    fitted = skews and len(prof) >= 4 and median(peak[:, 0]) < FIT_SNR * _sample_noise(prof)
    shift = _centre(prof, steps, peak[:, 0], fitted)
    # What a division guessed from the profiles' ends moved, the same estimator before it
    # and after (a seen albedo's division is no guess).
    moved = (shift - _centre(plain, steps, plain.max(axis=1), fitted) if scale is not None and albedo_image is None
             else np.zeros(len(prof)))
    above = prof > 0.5 * peak
    widths = 0.5 * np.count_nonzero(above, axis=1)
    if not skews:
        return Centred(points_px + shift[:, None] * directions, widths, peak[:, 0], np.zeros(len(prof)), moved)
    # The half-peak crossings nearest the ends, each interpolated between its two samples.
    n, rows = prof.shape[1], np.arange(len(prof))
    first = np.clip(np.argmax(above, axis=1), 1, n - 1)
    last = np.clip(n - 1 - np.argmax(above[:, ::-1], axis=1), 0, n - 2)
    half = 0.5 * peak[:, 0]

    def crossing(i, j):  # where the profile passes half its peak between samples i and j
        a, b = prof[rows, i], prof[rows, j]
        t = np.clip(np.where(b != a, (half - a) / np.where(b != a, b - a, 1), 0.5), 0, 1)
        return steps[i] + t * (steps[j] - steps[i])

    middle = 0.5 * (crossing(first - 1, first) + crossing(last + 1, last))
    return Centred(points_px + shift[:, None] * directions, widths, peak[:, 0],
                   np.where(above.any(axis=1), shift - middle, 0.0), moved, _spread(prof, steps, shift))


def _spread(prof: np.ndarray, steps: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Each profile's variance about ``centre``, px^2 along it, NaN where it has no light:
    the whole profile, unclipped (its noise averages out), less a baseline through a few
    samples at each end. Unlike the width at half the peak, variances add as the light
    sheet's profile and the lens' blur convolve."""
    e = max(1, min(3, prof.shape[1] // 4))
    x0, x1 = steps[:e].mean(), steps[-e:].mean()
    lo, hi = prof[:, :e].mean(axis=1, keepdims=True), prof[:, -e:].mean(axis=1, keepdims=True)
    p = prof - (lo + (hi - lo) * (steps - x0) / (x1 - x0))
    total = p.sum(axis=1)
    moment = (p * (steps[None, :] - centre[:, None]) ** 2).sum(axis=1)
    return np.where(total > 0, moment / np.where(total > 0, total, 1.0), np.nan)


def _centre(prof: np.ndarray, steps: np.ndarray, peak: np.ndarray, fitted: bool) -> np.ndarray:
    """Each profile's centre along ``steps``: its centroid, or where ``fitted``, the
    Gaussian's fitted from it (``_gauss_centres``)."""
    shift = _centroid_shift(prof, steps, peak[:, None])
    return _gauss_centres(prof, steps, shift, peak) if fitted else shift


def _centroid_shift(prof: np.ndarray, steps: np.ndarray, peak: np.ndarray) -> np.ndarray:
    """Each profile's centroid (its part above a quarter of its ``peak``, (N, 1)), along ``steps``."""
    wts = np.maximum(prof - 0.25 * peak, 0)
    total = wts.sum(axis=1)
    return np.where(total > 0, (wts * steps).sum(axis=1) / np.where(total > 0, total, 1), 0)


# Where a stripe's profiles peak under this many times a sample's noise, the noise governs
# their centres' errors (a centroid's is then 0.08 px or more, as much as the biases the
# measurement bounds): each profile's centre is a Gaussian's fitted to it
# (``_gauss_centres``). On a Gaussian profile that has 0.88 of the centroid's scatter (1.12
# against 1.27 times the Cramer-Rao bound, simulated 2.5-7 px wide). Brighter, the centroid
# stays: its biases are the ones the measurement bounds and undoes.
FIT_SNR = 25.0
FIT_STEPS = 6  # Gauss-Newton steps from the centroid


def _sample_noise(prof: np.ndarray) -> float:
    """One profile sample's noise, its standard deviation: from the differences of samples a
    pixel apart at the profiles' ends, off the stripe (robustly: their MAD)."""
    near = np.concatenate([prof[:, 0] - prof[:, 2], prof[:, -1] - prof[:, -3]])
    return 1.4826 * median(np.abs(near - median(near))) / math.sqrt(2)


def _gauss_centres(prof: np.ndarray, steps: np.ndarray, start: np.ndarray, peak: np.ndarray) -> np.ndarray:
    """Each profile's centre as a Gaussian's on a straight baseline fitted to it by least
    squares (height, centre, width and the baseline's two coefficients; Gauss-Newton from
    its centroid ``start`` and ``peak``, its variance as the width). Where a fit fails (no
    light, a width outside the profile, a centre more than a pixel from the centroid, not
    converged) the centroid stays."""
    x = steps.astype(np.float64)[None, :]
    y = prof.astype(np.float64)
    light = np.maximum(y, 0.0)
    total = light.sum(axis=1)
    var = (light * (x - start[:, None]) ** 2).sum(axis=1) / np.where(total > 0, total, 1.0)
    span = float(steps[-1] - steps[0])
    theta = np.stack([peak, start, np.clip(np.sqrt(np.maximum(var, 0.0)), 0.5, 0.25 * span),
                      np.zeros(len(y)), np.zeros(len(y))], axis=1).astype(np.float64)
    step = np.zeros_like(theta)
    for _ in range(FIT_STEPS):
        a, c, s = theta[:, :1], theta[:, 1:2], theta[:, 2:3]
        u = (x - c) / s
        g = np.exp(-0.5 * u * u)
        res = y - (a * g + theta[:, 3:4] + theta[:, 4:5] * x)
        jac = np.stack([g, a * g * u / s, a * g * u * u / s, np.ones_like(g), np.broadcast_to(x, g.shape)], axis=2)
        normal = np.einsum("nki,nkj->nij", jac, jac) + 1e-9 * np.eye(5)
        try:
            step = np.linalg.solve(normal, np.einsum("nki,nk->ni", jac, res)[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return start
        step[:, 1] = np.clip(step[:, 1], -1.0, 1.0)  # at most a pixel, and half the width, a step
        step[:, 2] = np.clip(step[:, 2], -0.5 * theta[:, 2], 0.5 * theta[:, 2])
        theta += step
    ok = (np.isfinite(theta).all(axis=1) & (theta[:, 0] > 0) & (theta[:, 2] > 0.3) & (theta[:, 2] < 0.5 * span)
          & (np.abs(theta[:, 1] - start) < 1.0) & (np.abs(step[:, 1]) < 0.01))
    return np.where(ok, theta[:, 1], start)


class Centred(NamedTuple):
    """What ``centroid_along`` gives: see there."""

    points_px: np.ndarray
    widths_px: np.ndarray
    peaks: np.ndarray
    skews_px: np.ndarray
    albedo_shift_px: np.ndarray
    spread_px2: np.ndarray | None = None  # the profiles' variances (with the skews only)
