import math

import cv2
import numpy as np
import pytest

from vision.axis import find_corners, fit_cylinder
from vision.geometry import angle_between_deg, distance_to_line, perpendicular_basis, rotation_about, unit


def _cylinder_points(rng, *, p0, d, r, noise=0.0, arc_deg=140, planes=(-80.0, 80.0), n=60):
    """Points on arcs of the cylinder where planes perpendicular to ~d cut it."""
    e1, e2 = perpendicular_basis(d)
    pts = []
    for s in planes:
        ang = np.radians(np.linspace(-arc_deg / 2, arc_deg / 2, n)) + 0.3
        ring = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
        pts.append(p0 + s * d + r * ring + rng.uniform(-1, 1, (n, 1)) * 0.5 * d)
    pts = np.concatenate(pts)
    return pts + noise * rng.standard_normal(pts.shape)


def test_fit_recovers_exact_cylinder_to_1e6():
    rng = np.random.default_rng(1)
    d = unit(np.array([1.0, 0.2, -0.1]))
    p0 = np.array([-30.0, 12.0, 640.0])
    pts = _cylinder_points(rng, p0=p0, d=d, r=25.0)
    start_d = rotation_about(np.array([0.0, 0.0, 1.0]), math.radians(3)) @ d
    fit = fit_cylinder(pts, p0 + np.array([0, 4.0, -6.0]), start_d, 22.0)
    assert math.radians(angle_between_deg(fit.direction, d)) < 1e-6
    assert distance_to_line(fit.point_mm, p0, d) < 1e-6
    assert abs(fit.radius_mm - 25.0) < 1e-6
    assert fit.rms_mm < 1e-6


def test_fit_with_fixed_radius_and_outliers():
    rng = np.random.default_rng(2)
    d = unit(np.array([0.1, 1.0, 0.3]))
    p0 = np.array([10.0, 500.0, 900.0])
    pts = _cylinder_points(rng, p0=p0, d=d, r=25.0, noise=0.05)
    pts[::25] += 8.0  # gross outliers: the robust loss must not follow them
    fit = fit_cylinder(pts, p0 + 3.0, d, 25.0, radius_fixed=True)
    assert fit.radius_mm == 25.0
    assert angle_between_deg(fit.direction, d) < 0.05
    assert distance_to_line(fit.point_mm, p0, d) < 0.05


def test_reported_sigmas_match_the_scatter():
    """The covariance's standard deviations agree with the spread over noisy repeats."""
    rng = np.random.default_rng(3)
    d = unit(np.array([1.0, 0.0, 0.05]))
    p0 = np.array([0.0, 0.0, 650.0])
    dir_errs, pos_errs, dir_sig, pos_sig = [], [], [], []
    for _ in range(60):
        pts = _cylinder_points(rng, p0=p0, d=d, r=25.0, noise=0.1, planes=(-60.0, 60.0))
        fit = fit_cylinder(pts, p0, d, 25.0)
        dir_errs.append(angle_between_deg(fit.direction, d))
        pos_errs.append(distance_to_line(fit.point_mm, p0, d))
        dir_sig.append(fit.direction_sigma_deg)
        pos_sig.append(fit.position_sigma_mm)
    # RMS of a 2-D error equals sqrt(var1 + var2), which is what is reported.
    assert np.sqrt(np.mean(np.square(dir_errs))) == pytest.approx(np.mean(dir_sig), rel=0.3)
    assert np.sqrt(np.mean(np.square(pos_errs))) == pytest.approx(np.mean(pos_sig), rel=0.3)


def test_weights_follow_each_points_own_noise():
    """Points of unequal noise: weighted by their inverse variances, the fit is the better
    estimate, and its reported sigmas still agree with its scatter."""
    rng = np.random.default_rng(4)
    d = unit(np.array([1.0, 0.1, 0.05]))
    p0 = np.array([0.0, 20.0, 650.0])
    errs = {True: [], False: []}
    sig = []
    for _ in range(40):
        pts = _cylinder_points(rng, p0=p0, d=d, r=25.0, planes=(-60.0, 60.0))
        radial = pts - p0 - np.outer((pts - p0) @ d, d)
        radial /= np.linalg.norm(radial, axis=1, keepdims=True)
        noise_mm = np.where(rng.random(len(pts)) < 0.5, 0.02, 0.4)
        pts += radial * (noise_mm * rng.standard_normal(len(pts)))[:, None]
        for weighted in (True, False):
            fit = fit_cylinder(pts, p0, d, 25.0, radius_fixed=True,
                               weights=1.0 / noise_mm**2 if weighted else None)
            errs[weighted].append(angle_between_deg(fit.direction, d))
            if weighted:
                sig.append(fit.direction_sigma_deg)
    rms = {k: np.sqrt(np.mean(np.square(v))) for k, v in errs.items()}
    assert rms[True] < 0.5 * rms[False]
    assert rms[True] == pytest.approx(np.mean(sig), rel=0.3)


def test_corners_of_a_drawn_quadrilateral():
    """A broad stripe's quadrilateral: the four corners, their pairing and the centre point.

    Its ends are wider than the 20 suppressed samples, as the thesis' broad stripes were.
    """
    quad = np.array([[40.0, 50.0], [160.0, 62.0], [156.0, 101.0], [44.0, 88.0]])
    img = np.zeros((140, 200), np.uint8)
    cv2.fillPoly(img, [np.rint(quad).astype(np.int32)], 255)
    contours, _ = cv2.findContours(img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    result = find_corners(contours[0].reshape(-1, 2))
    assert result is not None
    for corner in quad:
        assert np.min(np.linalg.norm(result.corners_px - corner, axis=1)) < 1.6
    ends = sorted(result.pair_midpoints_px.tolist())
    assert np.allclose(ends[0], (quad[0] + quad[3]) / 2, atol=1.0)
    assert np.allclose(ends[1], (quad[1] + quad[2]) / 2, atol=1.0)
    assert np.allclose(result.centre_px, quad.mean(axis=0), atol=1.0)


def test_corners_refuse_a_short_contour():
    assert find_corners(np.array([[0, 0], [1, 0], [1, 1], [0, 1]])) is None


@pytest.mark.parametrize("rho", [0.0, 0.8, 0.9])
def test_sigmas_cover_errors_correlated_along_each_stripe(rho):
    """Texture and dirt move a stripe's centres together over several pixels: radial errors
    correlated along each arc (first-order autoregressive, correlation ``rho`` between
    neighbours). Given each point's stripe, the reported sigmas cover the scatter over
    repeats (the issue's 90 % within 2 sigma) without being inflated where the errors are
    independent (the RMS error stays over half the sigma). ``rho`` 0.9 is a correlation over
    about ten points, a dirt blotch's size on the station's stripes; at 0.95 (twenty points,
    a third of a stripe: one or two independent points per stripe) it is 88 %, a limit of
    estimating a correlation from one stripe."""
    rng = np.random.default_rng(11)
    d = unit(np.array([1.0, 0.0, 0.05]))
    p0 = np.array([0.0, 0.0, 650.0])
    n = 60
    runs = np.repeat([0, 1], n)
    ratio = []
    for _ in range(150):
        pts = _cylinder_points(rng, p0=p0, d=d, r=25.0, planes=(-85.0, 85.0), n=n)
        noise = np.empty(2 * n)
        for k in range(2):
            e = rng.standard_normal(n)
            for i in range(1, n):
                e[i] = rho * e[i - 1] + math.sqrt(1 - rho * rho) * e[i]
            noise[k * n:(k + 1) * n] = 0.1 * e
        radial = pts - p0 - np.outer((pts - p0) @ d, d)
        pts = pts + noise[:, None] * radial / np.linalg.norm(radial, axis=1, keepdims=True)
        fit = fit_cylinder(pts, p0, d, 25.0, radius_fixed=True, runs=runs)
        ratio.append(angle_between_deg(fit.direction, d) / fit.direction_sigma_deg)
    ratio = np.array(ratio)
    assert np.mean(ratio <= 2) >= 0.9, np.percentile(ratio, [50, 90])
    assert np.sqrt(np.mean(ratio ** 2)) > 0.5, np.percentile(ratio, [50, 90])


def test_the_scatter_sigma_is_what_the_residuals_say_and_no_bias_pattern():
    """``scatter_covariance`` is what the points' own scatter says: with independent
    errors the whole sigma, matching the spread over repeats; with errors correlated along
    each stripe (0.9 between neighbours) their correlation taken in, covering the spread
    as the whole sigma does (some three times the white figure); a bias pattern (one stripe
    shifted as a whole, which no residual shows) leaves it as it was while the whole sigma
    grows."""
    rng = np.random.default_rng(12)
    d = unit(np.array([1.0, 0.0, 0.05]))
    p0 = np.array([0.0, 0.0, 650.0])
    n = 60
    runs = np.repeat([0, 1], n)
    white, corr = [], []
    for _ in range(80):
        pts = _cylinder_points(rng, p0=p0, d=d, r=25.0, noise=0.1, planes=(-85.0, 85.0), n=n)
        fit = fit_cylinder(pts, p0, d, 25.0, radius_fixed=True)
        assert fit.scatter_direction_sigma_deg == pytest.approx(fit.direction_sigma_deg, rel=1e-9)
        white.append((angle_between_deg(fit.direction, d), fit.scatter_direction_sigma_deg))
        pts = _cylinder_points(rng, p0=p0, d=d, r=25.0, planes=(-85.0, 85.0), n=n)
        e = rng.standard_normal(2 * n)
        for i in range(1, 2 * n):
            if i != n:
                e[i] = 0.9 * e[i - 1] + math.sqrt(1 - 0.81) * e[i]
        radial = pts - p0 - np.outer((pts - p0) @ d, d)
        pts = pts + 0.1 * e[:, None] * radial / np.linalg.norm(radial, axis=1, keepdims=True)
        fit = fit_cylinder(pts, p0, d, 25.0, radius_fixed=True, runs=runs)
        independent = fit_cylinder(pts, p0, d, 25.0, radius_fixed=True)
        biased = fit_cylinder(pts, p0, d, 25.0, radius_fixed=True, runs=runs, bias_mm=np.repeat([0.05, 0.0], n))
        assert biased.scatter_direction_sigma_deg == pytest.approx(fit.scatter_direction_sigma_deg, rel=1e-6)
        assert biased.direction_sigma_deg > fit.direction_sigma_deg
        corr.append((angle_between_deg(fit.direction, d), fit.scatter_direction_sigma_deg,
                     independent.scatter_direction_sigma_deg))
    err, sig = np.array(white).T
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(np.mean(sig), rel=0.3)
    err, scatter, white_only = np.array(corr).T
    assert np.sqrt(np.mean(err ** 2)) > 2 * np.mean(white_only)  # taken as independent, far too small
    assert np.mean(err <= 2 * scatter) >= 0.9


def test_a_stripe_shifted_as_a_whole_is_in_the_sigma_by_its_size():
    """One stripe's points all moved outward by b (what a skewed profile may do): the fit's
    direction and position move by what the bias term adds to their variance (its response
    is linear), checked by fitting the shifted points, radius given."""
    rng = np.random.default_rng(4)
    d, p0, r = unit(np.array([1.0, 0.05, -0.03])), np.array([0.0, 10.0, 600.0]), 25.0
    pts = _cylinder_points(rng, p0=p0, d=d, r=r, noise=0.03)  # the same noise in both fits
    n = len(pts) // 2
    v = pts - p0
    radial = v - np.outer(v @ d, d)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    b = 0.05  # mm, the first stripe only
    pattern = np.zeros(len(pts))
    pattern[:n] = b
    runs = np.repeat([0, 1], n)
    clean = fit_cylinder(pts, p0, d, r, radius_fixed=True, runs=runs)
    with_bias = fit_cylinder(pts, p0, d, r, radius_fixed=True, runs=runs, bias_mm=np.vstack([pattern, 0 * pattern]))
    moved = pts + pattern[:, None] * radial
    shifted = fit_cylinder(moved, p0, d, r, radius_fixed=True, runs=runs)
    added_deg = math.sqrt(with_bias.direction_sigma_deg ** 2 - clean.direction_sigma_deg ** 2)
    assert math.isclose(added_deg, angle_between_deg(shifted.direction, clean.direction), rel_tol=0.02)
    assert with_bias.position_sigma_mm > clean.position_sigma_mm


def test_the_axis_points_sigma_carries_the_position_direction_covariance():
    """One stripe four times as precise as the other (weighted so): the fit's position at
    the data's middle and its direction are correlated, and the axis where it crosses each
    plane scatters as ``sigma_at_mm`` says, over noisy repeats, at both planes; the position
    and direction sigmas alone (their hypot over the lever) miss it at one of them."""
    rng = np.random.default_rng(7)
    d = unit(np.array([1.0, 0.03, 0.05]))
    p0 = np.array([0.0, 0.0, 650.0])
    planes = (-80.0, 80.0)
    noise = np.repeat([0.12, 0.03], 60)
    crossing = np.array([p0 + s * d for s in planes])
    errs, sigmas, hypots = [], [], []
    for _ in range(150):
        pts = _cylinder_points(rng, p0=p0, d=d, r=25.0, planes=planes)
        pts = pts + noise[:, None] * rng.standard_normal(pts.shape)
        fit = fit_cylinder(pts, p0, d, 25.0, radius_fixed=True, weights=1 / noise ** 2)
        t = (crossing - fit.point_mm) @ fit.direction
        on_axis = fit.point_mm + t[:, None] * fit.direction
        errs.append(distance_to_line(on_axis, p0, d))
        sigmas.append(fit.sigma_at_mm(crossing))
        hypots.append(np.hypot(fit.position_sigma_mm, math.radians(fit.direction_sigma_deg) * np.abs(t)))
    rms = np.sqrt(np.mean(np.square(errs), axis=0))
    assert rms == pytest.approx(np.mean(sigmas, axis=0), rel=0.2)
    assert (np.abs(np.mean(hypots, axis=0) / rms - 1) > 0.25).any()  # what the hypot alone says


def test_variogram_model_separates_white_noise_from_a_correlated_part():
    """A sensor's white noise (variance 1) over an exponentially correlated error (variance 4,
    rho 0.8): the model gives back each part, whose mix a single exponential would blur."""
    from vision.axis import variogram_model

    rng = np.random.default_rng(3)
    n, rho = 3000, 0.8
    slow = np.zeros(n)
    for i in range(1, n):
        slow[i] = rho * slow[i - 1] + math.sqrt(1 - rho * rho) * rng.standard_normal()
    n0, c, got = variogram_model(rng.standard_normal(n) + 2.0 * slow)
    assert n0 == pytest.approx(1.0, rel=0.25) and c == pytest.approx(4.0, rel=0.25)
    assert got == pytest.approx(rho, abs=0.06)
    n0, c, _ = variogram_model(rng.standard_normal(n))  # white alone
    assert c < 0.1 and n0 == pytest.approx(1.0, rel=0.1)
