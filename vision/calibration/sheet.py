"""The light sheet's thickness, read from its stripe on the flat target at each of a plane's
poses (``calibrate planes``).

A stripe's profile across it is the sheet's light seen through the lens: its variance in
the image is the sheet's (mm^2) times the square of the pixels a millimetre of the sheet's
thickness spans there, ``k``, plus the lens' blur (and the pixel's own width). ``k`` follows
from the target's pose and the plane (the sheet crosses the target obliquely, and depth
and tilt scale it); the blur is the same at every pose (the target within the lens' depth
of field). So a line through the poses' ``(k^2, variance)`` gives the sheet's variance as
its slope, with its standard error from the line's scatter. The measurement then bounds
blur by how much a stripe's spread exceeds the sheet's (``vision.measure``), where it
otherwise takes the whole width as blur.
"""

from __future__ import annotations

import math

import numpy as np

from vision.axis import student_factor
from vision.calibration import Camera, LightPlane
from vision.calibration.refine import View, on_target
from vision.geometry import median, unit
from vision.profiles import centroid_along
from vision.stripes import StripeParams

STEP_MM = 0.05  # the finite step through which the target's pose carries mm into pixels


def sheet_spread(camera: Camera, normal: np.ndarray, view: View, signal: np.ndarray) -> tuple[float, float] | None:
    """One pose: the median variance of the stripe's profiles across it, px^2, and the
    median ``k^2`` there, (px/mm)^2; None where the profiles hold no light.

    Args:
        normal: The light plane's unit normal, camera frame.
        view: The pose, with its stripe's centre points on the target's white.
        signal: (H, W) float32 the lit view less its dark view.
    """
    x = on_target(camera, view.R, view.t_mm, view.stripe_px)
    board = view.R[:, 2]
    along = unit(np.cross(normal, board))  # the stripe's line on the target
    across = unit(np.cross(board, along))  # on the target, square to it
    at = camera.project(x)
    tangent = camera.project(x + STEP_MM * along) - at
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    image_normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    # A millimetre of the sheet's thickness spans 1 / |normal . across| mm of the target.
    step = np.einsum("ij,ij->i", camera.project(x + STEP_MM * across) - at, image_normal)
    k = np.abs(step) / STEP_MM / max(abs(float(normal @ across)), 1e-6)
    first = centroid_along(signal, view.stripe_px, image_normal, 0.5 * StripeParams().max_width_px)
    half = 1.5 * median(first.widths_px) + 1.0
    spread = centroid_along(signal, view.stripe_px, image_normal, half).spread_px2
    ok = np.isfinite(spread) & np.isfinite(k)
    if ok.sum() < 8:
        return None
    return median(spread[ok]), median(k[ok] ** 2)


MIN_POSES = 4  # a line's scatter from two degrees of freedom at least (from one, measured: 1.22 +- 0.006 mm for 1.16)


def fit_sheet(spreads: list[tuple[float, float]]) -> tuple[float, float] | None:
    """The sheet's standard deviation across its plane, mm, and that estimate's standard
    deviation, from the poses' ``(variance, k^2)`` (``sheet_spread``): the slope of the line
    ``variance = k^2 sheet^2 + blur^2`` through them, its standard error from the line's
    scatter, widened as Student's t for the few poses it rests on. None with fewer than
    ``MIN_POSES`` poses, or poses that all see the sheet at one scale (they cannot tell it
    from blur)."""
    if len(spreads) < MIN_POSES:
        return None
    y, k2 = np.array(spreads, dtype=np.float64).T
    a = np.column_stack([k2, np.ones_like(k2)])
    if np.ptp(k2) < 0.05 * np.mean(k2):
        return None
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    res = y - a @ coef
    cov = float(res @ res) / (len(y) - 2) * np.linalg.inv(a.T @ a)
    var, var_sigma = float(coef[0]), math.sqrt(max(float(cov[0, 0]), 0.0)) * student_factor(len(y) - 2)
    if var <= 0:
        return 0.0, math.sqrt(var_sigma)
    sheet = math.sqrt(var)
    # d sqrt(v) = dv / (2 sqrt(v)), and no wider than sqrt(sigma) (a variance near zero).
    return sheet, min(var_sigma / (2 * sheet), math.sqrt(var_sigma))


def describe_sheet(plane: LightPlane) -> str:
    """The plane's light sheet as ``calibrate planes`` and the calibration page say it."""
    if plane.sheet_mm is None:
        return f"light sheet not measured ({MIN_POSES} or more poses with dark views needed)"
    return f"light sheet {plane.sheet_mm:.2f} mm (sigma {plane.sheet_sigma_mm:.2f})"
