"""Light-stripe detection and sub-pixel centre lines, for stripes of any orientation.

1. The signal: the frame minus its projectors-off frame when one is given.
2. Candidate regions: on a reduced image (and, without a dark frame, after a top-hat that
   removes ambient light on surfaces broader than a stripe), a threshold relative to the
   noise and to the maximum (as the 2018 pipe-inspection report does); connected
   regions (by their outer contours) kept by size.
3. Centre lines (Steger 1998): in each region, the Hessian of the Gaussian-smoothed
   signal gives each ridge pixel's normal; the sub-pixel centre is the extremum of the
   second-order Taylor expansion along that normal. The profile across the stripe is
   then re-centred by its intensity-weighted centroid along the same normal, with a
   linear baseline removed (``StripeParams.centre``; ``vision.profiles``).
4. Chains: ridge pixels that touch form one stripe; chains are ordered along their length.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from vision.geometry import median
from vision.profiles import ALBEDO_MIN_LIGHT, centroid_along


@dataclass(frozen=True)
class StripeParams:
    """Settings of the stripe detector.

    Attributes:
        max_width_px: Widest stripe expected (full-resolution pixels); the top-hat and the
            search window follow from it.
        rel_threshold: Threshold as a fraction of the brightest signal.
        noise_threshold: Threshold in robust standard deviations of the signal's noise.
        min_points: Fewest centre points a stripe must have.
        centre: ``"centroid"`` (Steger's normal, then the weighted centroid across the
            stripe) or ``"steger"`` (Steger's Taylor extremum alone).
    """

    max_width_px: float = 12.0
    rel_threshold: float = 0.12
    noise_threshold: float = 6.0
    min_points: int = 8
    centre: str = "centroid"


@dataclass(frozen=True)
class Stripe:
    """One detected stripe.

    Attributes:
        centre_px: (N, 2) sub-pixel centre points ``(u, v)`` in distorted pixel
            coordinates, ordered along the stripe.
        normal_px: (N, 2) unit normals across the stripe at those points.
        peak: (N,) signal at the centre points (grey levels above background).
        bbox: ``(x0, y0, x1, y1)`` of the region searched, full-resolution pixels.
        width_px: Median width of the stripe at half its peak, across it (NaN when not traced).
        traced: False for a region set aside before tracing (``detect_stripes``'s
            ``set_aside``): its ``centre_px`` is then only the region's coarse centre
            line, its normals and peaks zero.
    """

    centre_px: np.ndarray
    normal_px: np.ndarray
    peak: np.ndarray
    bbox: tuple[int, int, int, int]
    width_px: float
    traced: bool = True


def stripe_signal(image: np.ndarray, dark: np.ndarray | None) -> np.ndarray:
    """Stripe light and whatever ambient light remains: ``image - dark``, or ``image``.

    Args:
        image: (H, W) uint8 frame.
        dark: (H, W) uint8 projectors-off frame of the same scene, or None.
    """
    return image if dark is None else cv2.subtract(image, dark)


class RoomLight(NamedTuple):
    """A dark frame's view of the surface within a box (``centring_signal``): the room's
    light on it, which the albedo scales as it scales a stripe's."""

    fine: np.ndarray  # lightly smoothed (0.7 px: texture a few pixels across kept, its noise halved)
    smooth: np.ndarray  # smoothed over the dark frame's smoothing (slow changes kept, its noise gone)
    textured: bool  # whether it is textured finely (the first varies beyond the second by far more than noise)


def centring_signal(image: np.ndarray, dark: np.ndarray | None, bbox: tuple[int, int, int, int],
                    smooth_px: float) -> tuple[np.ndarray, RoomLight | None]:
    """The light within a box for the fine centring of stripes, and the room's light on the
    surface there when a dark frame shows it.

    Without a dark frame: the frame itself, no room light. With one: subtracting it as it
    is would add its noise to every centre (on the station set in strong ambient light, 20 %
    more direction error), so the frame minus its dark frame smoothed (Gaussian, sigma
    ``smooth_px``), which still takes off ambient light that varies over a stripe's width or
    more; the centroid's straight baseline (``vision.profiles.centroid_along``) takes off the rest. On a
    textured surface, though, the room's light under the stripe varies as finely as the
    texture: there the dark frame lightly smoothed (0.7 px) is what is subtracted. Textured
    means that the light smoothing less the ``smooth_px`` one varies by more than three
    times what its noise would (on a plain surface, or in a room too dark to tell, it would
    add noise and take nothing off).

    The room's light is returned wherever the room lights the surface enough to read it
    (``ALBEDO_MIN_LIGHT``): the albedo, which scales the stripe's light too
    (``centroid_along(albedo_image=)`` divides by it; ``room_light_along`` reads it along a
    stripe).

    Args:
        image: (H, W) uint8 frame.
        dark: (H, W) uint8 projectors-off frame, or None.
        bbox: ``(x0, y0, x1, y1)`` of the box.
        smooth_px: Smoothing of the dark frame.

    Returns:
        ``(signal, room)``: (y1 - y0, x1 - x0) float32, and the room's light or None.
    """
    x0, y0, x1, y1 = bbox
    out = image[y0:y1, x0:x1].astype(np.float32)
    if dark is None:
        return out, None
    # Smooth over the box widened by the kernel's reach, so its border is not mirrored in.
    r = int(math.ceil(3 * smooth_px))
    wx0, wy0 = max(0, x0 - r), max(0, y0 - r)
    window = dark[wy0:min(dark.shape[0], y1 + r), wx0:min(dark.shape[1], x1 + r)].astype(np.float32)
    inside = (slice(y0 - wy0, y1 - wy0), slice(x0 - wx0, x1 - wx0))
    ambient = cv2.GaussianBlur(window, (0, 0), smooth_px)
    lit = ambient[inside] > 2 * ALBEDO_MIN_LIGHT
    if lit.sum() < 64:
        return out - ambient[inside], None
    fine = cv2.GaussianBlur(window, (0, 0), 0.7)
    noise = 1.4826 * median(np.abs((window - fine)[inside][lit]))  # one pixel's, nearly
    texture = 1.4826 * median(np.abs((fine - ambient)[inside][lit]))
    # A 0.7 px Gaussian leaves about 0.4 of white noise; what it takes off is about 0.9 of it.
    room = RoomLight(fine[inside], ambient[inside], bool(texture > 3 * 0.4 * noise / 0.9))
    return out - (room.fine if room.textured else room.smooth), room


def room_light_along(room: np.ndarray, points_px: np.ndarray) -> np.ndarray | None:
    """The room's light on the surface at points of a stripe (``RoomLight.fine``, in its
    box's pixels), (N,) grey levels: the albedo under the stripe as the room shows it, and
    only it (a glint of the projectors is not in it), or None where the room is too dim
    there to read an albedo."""
    at = points_px.astype(np.float32)
    light = cv2.remap(room, at[:, :1], at[:, 1:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0]
    return light if len(light) and median(light) >= 2 * ALBEDO_MIN_LIGHT else None


def _reduction(shape: tuple[int, int]) -> int:
    """Factor by which candidate regions are searched at reduced resolution."""
    return max(1, int(round(max(shape) / 640)))


def detect_stripes(image: np.ndarray, dark: np.ndarray | None = None,
                   params: StripeParams = StripeParams(), *,
                   set_aside: Callable[[np.ndarray], bool] | None = None) -> list[Stripe]:
    """Find every light stripe in a frame and its sub-pixel centre line.

    Args:
        image: (H, W) uint8 frame with the projectors on.
        dark: (H, W) uint8 frame with the projectors off, or None.
        params: Detector settings.
        set_aside: Given a candidate region's coarse centre line ((N, 2) distorted
            pixels: the mean of its pixels across it, every 4 px along it), whether to
            leave it untraced; the measurement sets straight regions (a wall) aside so.

    Returns:
        The traced stripes, longest first, then the regions set aside (``traced`` False).
        Nothing is assigned to a light plane here.
    """
    signal = stripe_signal(image, dark)
    f = _reduction(signal.shape)
    small = signal if f == 1 else cv2.resize(
        signal, (signal.shape[1] // f, signal.shape[0] // f), interpolation=cv2.INTER_AREA)
    if dark is None:
        # Top-hat: what is brighter than its surroundings within the widest stripe.
        k = int(np.ceil(params.max_width_px / f)) + 2 | 1
        small = cv2.morphologyEx(small, cv2.MORPH_TOPHAT, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    # Noise level from a sparse sample (about 5000 pixels); stripes cover a small part of the frame.
    step = max(1, int(math.sqrt(small.size / 5000)))
    sample = small[::step, ::step].astype(np.float32)
    med = median(sample)
    mad = median(np.abs(sample - med)) * 1.4826
    if mad == 0:
        # More than half the sample on one grey level: the quantisation is coarser than the
        # noise and the MAD says nothing of it. The 90th percentile then lies a step q up,
        # which noise reaches from q / 2 on; a Gaussian's 90th percentile is 1.28 sigma up.
        q = float(np.partition(sample.ravel(), int(0.9 * sample.size))[int(0.9 * sample.size)]) - med
        mad = 0.5 * q / 1.2816
    top = float(small.max())
    threshold = max(med + params.noise_threshold * mad, med + params.rel_threshold * (top - med), med + 1.0)
    _, binary = cv2.threshold(small, math.floor(threshold), 1, cv2.THRESH_BINARY)
    # Each connected region by its outer boundary (with RETR_CCOMP a region inside another's
    # hole is an outer boundary too); ten times faster than labelling every pixel.
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    # Noise leaves hundreds of specks; a stripe of ``min_points`` full-resolution pixels
    # has a boundary of ``min_points / f`` reduced pixels or more. Longest boundary first.
    length = np.fromiter(map(len, contours), int, len(contours))
    shortest = max(4, params.min_points // f)
    keep = np.nonzero((length >= shortest) & (hierarchy[0][:, 3] < 0))[0] if contours else np.zeros(0, int)
    outer = [(cv2.boundingRect(contours[i]), contours[i]) for i in keep[np.argsort(-length[keep], kind="stable")]]
    outer = [(box, c) for box, c in outer if box[2] * box[3] * f * f >= params.min_points]
    sigma = max(1.0, params.max_width_px / 8)
    margin = int(np.ceil(3 * sigma)) + 2
    # Every region's window, padded by mirroring, stacked into one mosaic: the filters and
    # the ridge test then run once per frame, not once per region, with the same result.
    pad = int(np.ceil(4 * sigma)) + 3
    rois, masks, boxes, aside = [], [], [], []
    for (x, y, bw, bh), contour in outer[:64]:
        x0, y0 = max(0, x * f - margin), max(0, y * f - margin)
        x1 = min(signal.shape[1], (x + bw) * f + margin)
        y1 = min(signal.shape[0], (y + bh) * f + margin)
        if set_aside is not None and _long_and_thin(contour):
            line = _coarse_centre_line(contour.reshape(-1, 2), f)
            if len(line) >= params.min_points and set_aside(line):
                aside.append(Stripe(line, np.zeros_like(line), np.zeros(len(line)), (x0, y0, x1, y1), math.nan,
                                    traced=False))
                continue
        region = np.zeros(((y1 + f - 1) // f - y0 // f, (x1 + f - 1) // f - x0 // f), np.uint8)
        cv2.drawContours(region, [contour], 0, 1, thickness=cv2.FILLED, offset=(-(x0 // f), -(y0 // f)))
        if f > 1:
            region = cv2.resize(region, (region.shape[1] * f, region.shape[0] * f), interpolation=cv2.INTER_NEAREST)
        region = region[y0 % f:y0 % f + (y1 - y0), x0 % f:x0 % f + (x1 - x0)]
        rois.append(cv2.copyMakeBorder(_roofed(signal[y0:y1, x0:x1], image[y0:y1, x0:x1]),
                                       pad, pad, pad, pad, cv2.BORDER_REFLECT_101))
        masks.append(cv2.dilate(region, np.ones((3, 3), np.uint8), iterations=f))
        boxes.append((x0, y0, x1, y1))
    if not rois:
        return aside
    width = max(r.shape[1] for r in rois)
    mosaic = np.zeros((sum(r.shape[0] for r in rois), width), np.float32)
    region_mask = np.zeros(mosaic.shape, np.uint8)
    origin = np.zeros((len(rois), 2))  # image position of each window's mosaic (0, 0)
    row = 0
    for i, (roi, mask, (x0, y0, _, _)) in enumerate(zip(rois, masks, boxes)):
        h, w = roi.shape
        mosaic[row:row + h, :w] = roi
        region_mask[row + pad:row + h - pad, pad:w - pad] = mask
        origin[i] = (x0 - pad, y0 - pad - row)
        row += h
    owner = np.repeat(np.arange(len(rois)), [r.shape[0] for r in rois])
    return _centre_lines(mosaic, region_mask, owner, origin, boxes, sigma, pad, params) + aside


SATURATED = 254  # grey level from which a pixel is taken as clipped by the sensor


def _roofed(signal: np.ndarray, image: np.ndarray) -> np.ndarray:
    """A window of the signal for the ridge search, where the sensor clipped turned from a
    plateau into a roof: over-exposed, a stripe's top is flat and has no ridge, so each
    clipped pixel is raised by its distance from the plateau's edge. Its centre line is
    then the ridge; the centres are taken afterwards from the frame itself (a clipped
    profile is still symmetric about it)."""
    clipped = image >= SATURATED
    if not clipped.any():
        return signal
    dist = cv2.distanceTransform(clipped.astype(np.uint8), cv2.DIST_L2, 3)
    return signal.astype(np.float32) + 16.0 * dist


def _long_and_thin(contour: np.ndarray) -> bool:
    """Whether a region is at least eight times longer than wide (its smallest enclosing
    rectangle): only such a region is worth testing for straightness before tracing."""
    (_, _), (w, h), _ = cv2.minAreaRect(contour)
    return max(w, h) >= 8 * max(1.0, min(w, h))


def _coarse_centre_line(outline: np.ndarray, f: int, step_px: float = 4.0) -> np.ndarray:
    """A thin region's centre line from its outline alone: the mean position of the outline
    points (both sides of the region) in each slice ``step_px`` long along their principal
    direction, (N, 2) full-resolution pixels.

    Args:
        outline: (M, 2) boundary pixels at the reduced resolution (``f`` full pixels each).
    """
    pts = outline * f + 0.5 * (f - 1)
    vx, vy = cv2.fitLine(outline, cv2.DIST_L2, 0, 0.01, 0.01).ravel()[:2]  # the principal axis
    along = pts @ (vx, vy)
    slot = ((along - along.min()) // step_px).astype(np.intp)
    count = np.bincount(slot)
    full = count > 0
    return np.stack([np.bincount(slot, pts[:, k])[full] / count[full] for k in range(2)], axis=1)


def _centre_lines(mosaic: np.ndarray, region_mask: np.ndarray, owner: np.ndarray, origin: np.ndarray,
                  boxes: list[tuple[int, int, int, int]], sigma: float, pad: int, params: StripeParams) -> list[Stripe]:
    """Steger ridge points of the candidate regions, linked into ordered chains.

    ``owner[row]`` is the region whose window holds mosaic row ``row``; ``origin[i]`` is
    what turns region ``i``'s mosaic coordinates into image coordinates.
    """
    ys, xs, (g_c, gx, gy, hxx, hyy, hxy) = _ridge_candidates(mosaic, region_mask, sigma)
    if len(xs) < params.min_points:
        return []
    half_tr = 0.5 * (hxx + hyy)
    root = np.sqrt(0.25 * (hxx - hyy) ** 2 + hxy * hxy)
    lam = half_tr - root  # the most negative eigenvalue: curvature across a bright ridge
    # Eigenvector of lam; take the better-conditioned of the two algebraic forms.
    use2 = np.abs(hxx - lam) < np.abs(hyy - lam)
    nx, ny = np.where(use2, lam - hyy, hxy), np.where(use2, hxy, lam - hxx)
    norm = np.hypot(nx, ny)
    # Line-like, not blob-like: the curvature across dominates the one along (this drops
    # the rounded ends, where the normal is undefined).
    ok = (lam < -2 * np.abs(half_tr + root)) & (norm > 0)
    norm[~ok] = 1
    nx /= norm
    ny /= norm
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -(gx * nx + gy * ny) / lam
    ok &= (np.abs(t * nx) <= 0.5) & (np.abs(t * ny) <= 0.5)
    # A ridge must be bright and curve clearly more than the noise does: relative to the
    # strongest ridge near it (within about ``pad``, so never in another region's window),
    # a fifth of its smoothed signal and of its curvature. Near, not in the whole region: a
    # glint along the beam may be far brighter than the stripe that crosses it.
    # On cells of ``cell`` pixels (the strongest in each), then over the cells within reach.
    cell = 4
    k = 2 * (pad // cell) + 1
    shape = (mosaic.shape[0] // cell + 1, mosaic.shape[1] // cell + 1)
    cy, cx = ys[ok] // cell, xs[ok] // cell
    lam_cell = np.zeros(shape, np.float32)
    g_cell = np.zeros(shape, np.float32)
    np.minimum.at(lam_cell, (cy, cx), lam[ok].astype(np.float32))
    np.maximum.at(g_cell, (cy, cx), g_c[ok].astype(np.float32))
    kernel = np.ones((k, k), np.uint8)
    lam_near = cv2.erode(lam_cell, kernel)[ys // cell, xs // cell]
    g_near = cv2.dilate(g_cell, kernel)[ys // cell, xs // cell]
    ok &= (lam < 0.2 * lam_near) & (g_c > 0.2 * g_near)
    if ok.sum() < params.min_points:
        return []
    xs, ys, t = xs[ok], ys[ok], t[ok]
    nvec = np.stack([nx[ok], ny[ok]], axis=1)
    centre = np.stack([xs + t * nvec[:, 0], ys + t * nvec[:, 1]], axis=1)
    centred, widths = centroid_along(mosaic, centre, nvec, max(2.0, 0.5 * params.max_width_px), skews=False)[:2]
    if params.centre == "centroid":
        centre = centred
    peak = cv2.remap(mosaic, centre[:, :1].astype(np.float32), centre[:, 1:].astype(np.float32),
                     cv2.INTER_LINEAR).ravel()

    chain = _link(ys, xs, nvec, mosaic.shape)
    centre += origin[owner[ys]]
    # Order each chain along its principal direction (from its 2x2 scatter matrix).
    n = chain.max() + 1
    count = np.bincount(chain, minlength=n).astype(float)
    safe = np.maximum(count, 1)
    mean = np.stack([np.bincount(chain, centre[:, k], n) for k in range(2)], axis=1) / safe[:, None]
    dev = centre - mean[chain]
    sxx = np.bincount(chain, dev[:, 0] ** 2, n)
    syy = np.bincount(chain, dev[:, 1] ** 2, n)
    sxy = np.bincount(chain, dev[:, 0] * dev[:, 1], n)
    angle = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    along = dev[:, 0] * np.cos(angle)[chain] + dev[:, 1] * np.sin(angle)[chain]
    by_chain = np.lexsort((along, chain))
    chain_sorted, along_sorted = chain[by_chain], along[by_chain]
    bounds = np.searchsorted(chain_sorted, np.arange(n + 1))
    # The smoothing kernel straddles a stripe's ends: drop what lies within its reach.
    trim = sigma + 1
    out = []
    for c in np.argsort(-count[1:], kind="stable") + 1:
        if count[c] < params.min_points:
            break
        idx = by_chain[bounds[c]:bounds[c + 1]]
        a = along_sorted[bounds[c]:bounds[c + 1]]
        idx = idx[(a > a[0] + trim) & (a < a[-1] - trim)]
        if len(idx) < params.min_points:
            continue
        out.append(Stripe(
            centre_px=centre[idx],
            normal_px=nvec[idx],
            peak=peak[idx],
            bbox=boxes[int(owner[ys[idx[0]]])],
            width_px=median(widths[idx]),
        ))
    return out


def _link(ys: np.ndarray, xs: np.ndarray, normals: np.ndarray, shape: tuple[int, int],
          max_turn_deg: float = 50.0) -> np.ndarray:
    """Chains of ridge pixels: pixels that touch (8-neighbours, after closing gaps of a
    pixel or two), apart from those where the ridge turns at once (Steger's linking
    asks the normals of linked pixels to agree).

    A stripe's normal turns slowly along it; where a specular highlight running along the
    beam meets a stripe, or a stripe crosses a bright edge, it turns at once. The ridge
    pixels with a neighbour (within the linking reach) whose normal differs by more than
    ``max_turn_deg`` are left out, which cuts the two apart (the stripe's pieces are
    joined later if they lie on one curve in one light plane). The windows' padding keeps
    regions apart.

    Returns:
        (N,) chain number of each pixel, 0 for the pixels left out.
    """
    reach, dy, dx = _LINK_REACH, _LINK_DY, _LINK_DX
    h, w = shape
    # The normal's orientation in tenths of a degree, [0, 1800), -1 off the ridge.
    angle = np.full((h + reach, w + 2 * reach), -1, np.int16)
    theta = (np.rint(np.degrees(np.arctan2(normals[:, 1], normals[:, 0])) * 10).astype(np.int64) % 1800
             ).astype(np.int16)
    angle[ys, xs + reach] = theta
    other = angle[ys[:, None] + dy, xs[:, None] + dx + reach]
    diff = np.abs(other - theta[:, None]) % 1800  # within int16: |other - theta| < 3600
    turn = (other >= 0) & (np.minimum(diff, 1800 - diff) > 10 * max_turn_deg)
    # Both ends of a turning pair are left out.
    cut = turn.any(axis=1)
    rows, cols = np.nonzero(turn)
    partner = np.zeros((h + reach, w + 2 * reach), bool)
    partner[ys[rows] + dy[cols], xs[rows] + dx[cols] + reach] = True
    cut |= partner[ys, xs + reach]
    ridge = np.zeros(shape, np.uint8)
    ridge[ys[~cut], xs[~cut]] = 1
    ridge = cv2.dilate(ridge, np.ones((3, 3), np.uint8))
    _, lab = cv2.connectedComponentsWithAlgorithm(ridge, 8, cv2.CV_32S, cv2.CCL_BBDT)
    return np.where(cut, 0, lab[ys, xs])


def _half_neighbourhood(reach: int) -> tuple[np.ndarray, np.ndarray]:
    """The offsets ``(dy, dx)`` of half the pixels within ``reach`` (each pair once)."""
    dy, dx = np.mgrid[0:reach + 1, -reach:reach + 1].reshape(2, -1)
    half = (dy > 0) | (dx > 0)
    return dy[half], dx[half]


_LINK_REACH = 3  # ``_link``'s: a dilation by one, then 8-neighbours: pixels up to 3 apart touch
_LINK_DY, _LINK_DX = _half_neighbourhood(_LINK_REACH)


def _ridge_candidates(image: np.ndarray, region_mask: np.ndarray, sigma: float
                      ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Pixels of the regions that may lie on a ridge, with the smoothed image's derivatives there.

    A ridge pixel lies within 0.71 px of the centre line, near the top of the smoothed
    profile across the stripe; a pixel below 0.6 of its brightest neighbour lies on a
    flank and is not examined further (on the bench sets this keeps every ridge point but
    one in 16000, and half to nine tenths of the regions' pixels: flat ambient light
    passes, which the ridge tests then drop). The derivatives are taken at the candidates
    only, not filtered over the whole mosaic.

    Returns:
        ``(ys, xs, [g, gx, gy, gxx, gyy, gxy])``: the candidates in row-major order and, at
        each, the smoothed image and its central differences.
    """
    g = cv2.GaussianBlur(image, (0, 0), sigma)
    near_top = cv2.compare(g, 0.6 * cv2.dilate(g, np.ones((3, 3), np.uint8)), cv2.CMP_GE)
    flat = np.flatnonzero(cv2.bitwise_and(region_mask, near_top))
    w = image.shape[1]
    ys, xs = np.divmod(flat, w)
    # The 3x3 neighbourhood; candidates lie inside their padded windows, never on the border.
    gf = g.ravel()
    c, left, right, up, down = (np.take(gf, flat + k) for k in (0, -1, 1, -w, w))
    cross = np.take(gf, flat + w + 1) - np.take(gf, flat + w - 1) - np.take(gf, flat - w + 1) + np.take(gf, flat - w - 1)
    return ys, xs, [c, 0.5 * (right - left), 0.5 * (down - up), right - 2 * c + left, down - 2 * c + up, 0.25 * cross]


SATURATED_SHARE = 0.1  # the exposure warns when more of the stripes' centre points saturate
FAINT_PEAK = 25.0  # ... or when their median peak is below this (grey levels above background)
DIM_PEAK = 64.0  # ... or below this (a quarter of the range) while a beam is refused


def exposure_of(image: np.ndarray, stripes: tuple[Stripe, ...] | list[Stripe], *, refused: bool = False) -> dict:
    """How well the stripes are exposed, read where they are.

    A stripe centre's uncertainty falls as its peak rises against the sensor's noise, up to
    saturation; so stripes under a quarter of the range are called dim when a beam was
    refused (``refused``: not found, or too uncertain), since brighter ones would help it.

    Returns:
        ``saturated_share`` (of the traced stripes' centre points at or above
        ``SATURATED``), ``peak_median`` (grey levels above background) and ``warning``
        ("" when neither is out of bounds; else what is wrong and what to change).
    """
    traced = [s for s in stripes if s.traced and len(s.centre_px)]
    if not traced:
        return {"saturated_share": None, "peak_median": None, "warning": ""}
    centres = np.concatenate([s.centre_px for s in traced])
    h, w = image.shape[:2]
    u = np.clip(np.rint(centres[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(centres[:, 1]).astype(int), 0, h - 1)
    share = float(np.mean(image[v, u] >= SATURATED))
    peak = float(np.median(np.concatenate([s.peak for s in traced])))
    warning = ""
    if share > SATURATED_SHARE:
        warning = (f"stripes saturated at {share:.0%} of their centre points: lower camera.exposure_us or "
                   f"camera.gain_db (a flat-topped stripe's centre is less certain)")
    elif peak < FAINT_PEAK:
        warning = (f"stripes faint ({peak:.0f} grey levels above background at their centre): raise "
                   f"camera.exposure_us or camera.gain_db, or the projectors' power")
    elif peak < DIM_PEAK and refused:
        warning = (f"stripes dim ({peak:.0f} of 255 grey levels above background at their centre) and a beam "
                   f"refused: brighter stripes give smaller sigmas; raise camera.exposure_us or camera.gain_db")
    return {"saturated_share": round(share, 3), "peak_median": round(peak, 1), "warning": warning}
