"""Beam axes from stripes: the 1988 corner method, and a robust least-squares cylinder fit."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from vision.geometry import median, perpendicular_basis, unit
from vision.stripes import Stripe, stripe_signal


@dataclass(frozen=True)
class Corners:
    """The 1988 method's construction on one stripe, in distorted pixel coordinates.

    Attributes:
        corners_px: (4, 2) the four contour corners.
        pair_midpoints_px: (2, 2) midpoints of the two closest-corner pairs (the stripe's ends).
        centre_px: (2,) midpoint of the two pair midpoints: the stripe's centre point.
    """

    corners_px: np.ndarray
    pair_midpoints_px: np.ndarray
    centre_px: np.ndarray


def stripe_contour(image: np.ndarray, dark: np.ndarray | None, stripe: Stripe) -> np.ndarray:
    """Outer contour of a stripe's thresholded blob, repeated pixels removed.

    The threshold is half the stripe's median peak, on the signal (``stripe_signal``) within
    the stripe's box; the blob is the connected region that holds most of its centre points.

    Args:
        image: (H, W) uint8 frame.
        dark: (H, W) uint8 projectors-off frame, or None.
        stripe: The stripe.

    Returns:
        (N, 2) integer pixel coordinates in contour order (full frame).
    """
    x0, y0, x1, y1 = stripe.bbox
    roi = stripe_signal(image[y0:y1, x0:x1], None if dark is None else dark[y0:y1, x0:x1])
    binary = (roi > 0.5 * median(stripe.peak)).astype(np.uint8)
    _, lab = cv2.connectedComponentsWithAlgorithm(binary, 8, cv2.CV_32S, cv2.CCL_BBDT)
    cu = np.clip(np.rint(stripe.centre_px[:, 0] - x0).astype(int), 0, roi.shape[1] - 1)
    cv_ = np.clip(np.rint(stripe.centre_px[:, 1] - y0).astype(int), 0, roi.shape[0] - 1)
    hits = lab[cv_, cu]
    hits = hits[hits > 0]
    if len(hits) == 0:
        return np.zeros((0, 2), int)
    blob = (lab == np.bincount(hits).argmax()).astype(np.uint8)
    contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=len).reshape(-1, 2)
    # A blob one pixel thin is traced out and back: keep each pixel once, in order.
    _, first = np.unique(contour, axis=0, return_index=True)
    return contour[np.sort(first)] + (x0, y0)


def find_corners(contour: np.ndarray, *, chord_samples: int = 10, suppress_samples: int = 20) -> Corners | None:
    """The 1988 thesis' corner finder on a closed contour.

    For every contour point, the perpendicular distance to the chord joining the points
    ``chord_samples`` before and after it; the highest peak is a corner, the distances
    ``suppress_samples`` either side of it are zeroed, and so on until four corners.
    The two closest corners form one pair (one end of the stripe), the other two the
    other; the stripe's centre point is the midpoint of the two pairs' midpoints.

    Args:
        contour: (N, 2) closed contour, in order.

    Returns:
        The construction, or None when the contour is too short for it.
    """
    n = len(contour)
    if n < 4 * suppress_samples // 2 + 4 or n < 2 * chord_samples + 4:
        return None
    p = contour.astype(np.float64)
    a = np.roll(p, chord_samples, axis=0)
    b = np.roll(p, -chord_samples, axis=0)
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    cross = np.abs(ab[:, 0] * (p[:, 1] - a[:, 1]) - ab[:, 1] * (p[:, 0] - a[:, 0]))
    dist = np.where(length > 0, cross / np.where(length > 0, length, 1), 0.0)
    corners = []
    for _ in range(4):
        j = int(np.argmax(dist))
        corners.append(p[j])
        dist[(np.arange(j - suppress_samples, j + suppress_samples + 1)) % n] = 0
    c = np.array(corners)
    pairs = [((0, 1), (2, 3)), ((0, 2), (1, 3)), ((0, 3), (1, 2))]
    (i, j), (k, m) = min(pairs, key=lambda pr: min(np.linalg.norm(c[pr[0][0]] - c[pr[0][1]]),
                                                   np.linalg.norm(c[pr[1][0]] - c[pr[1][1]])))
    mids = np.array([(c[i] + c[j]) / 2, (c[k] + c[m]) / 2])
    return Corners(c, mids, mids.mean(axis=0))


@dataclass(frozen=True)
class CylinderFit:
    """A fitted cylinder and its uncertainty.

    Attributes:
        point_mm: (3,) the axis point nearest the data's centroid, camera frame.
        direction: (3,) unit axis direction, camera frame.
        radius_mm: Radius (the given one when it was held fixed).
        rms_mm: RMS of the radial residuals of the points kept (robust weight > 0.5).
        direction_sigma_deg: Standard deviation of the direction (both tilts combined).
        position_sigma_mm: Standard deviation of ``point_mm`` across the axis.
        residuals_mm: (N,) signed radial residual of every point.
        radius_sigma_mm: Standard deviation of the radius (0 when it was held fixed).
        covariance: (4, 4) or (5, 5) of the parameters: two small rotations of
            ``direction`` toward ``e1, e2 = perpendicular_basis(direction)`` (rad), two
            offsets of ``point_mm`` along them (mm), and the radius when free; None when
            not known.
        scatter_covariance: The part of ``covariance`` the residuals give (their scatter,
            and with ``runs`` its correlation along each stripe): what the points' own
            scatter says, before the bias patterns no residual shows; None when not known.
    """

    point_mm: np.ndarray
    direction: np.ndarray
    radius_mm: float
    rms_mm: float
    direction_sigma_deg: float
    position_sigma_mm: float
    residuals_mm: np.ndarray
    radius_sigma_mm: float = 0.0
    covariance: np.ndarray | None = None
    scatter_covariance: np.ndarray | None = None

    @property
    def scatter_direction_sigma_deg(self) -> float | None:
        """The direction's standard deviation from the residuals alone."""
        c = self.scatter_covariance
        return None if c is None else math.degrees(math.sqrt(max(0.0, c[0, 0] + c[1, 1])))

    def sigma_at_mm(self, points_mm: np.ndarray, *, scatter_only: bool = False) -> np.ndarray:
        """Standard deviation of the axis at points along it (N,), mm: the position's and
        the direction's over each point's lever from ``point_mm``, and their covariance
        (which the two alone leave out: data on one side of the middle tie them); with
        ``scatter_only``, from ``scatter_covariance``."""
        t = (np.atleast_2d(points_mm) - self.point_mm) @ self.direction
        c = self.scatter_covariance if scatter_only else self.covariance
        if c is None:
            return np.hypot(self.position_sigma_mm, math.radians(self.direction_sigma_deg) * t)
        var = c[2, 2] + c[3, 3] + 2 * t * (c[0, 2] + c[1, 3]) + t * t * (c[0, 0] + c[1, 1])
        return np.sqrt(np.maximum(var, 0.0))


def fit_cylinder(points_mm: np.ndarray, point0_mm: np.ndarray, direction0: np.ndarray,
                 radius0_mm: float, *, radius_fixed: bool = False, iterations: int = 30,
                 weights: np.ndarray | None = None, runs: np.ndarray | None = None,
                 bias_mm: np.ndarray | None = None) -> CylinderFit:
    """Robust least-squares cylinder through 3-D points.

    Gauss-Newton on the radial residuals ``|(x - p) x d| - r`` with Huber weights
    (iteratively reweighted, scale from the residuals' MAD), re-linearised about the
    current axis each step: the direction moves by two small rotations, the point by
    two offsets across the axis, and the radius unless it is fixed. With ``weights`` the
    residuals are scaled by their square roots before the Huber weights and the robust
    scale are taken (weighted least squares: each residual in units of its own standard
    deviation). The covariance is ``s^2 (J^T W J)^-1`` at the solution.

    Args:
        points_mm: (N, 3) points on the surface, camera frame.
        point0_mm: (3,) a point near the axis to start from.
        direction0: (3,) a direction near the axis' to start from.
        radius0_mm: Starting radius, or the radius itself with ``radius_fixed``.
        radius_fixed: Hold the radius at ``radius0_mm``.
        iterations: Most Gauss-Newton steps.
        weights: (N,) relative inverse variances of the points' radial residuals, or None
            for equal ones.
        runs: (N,) stripe number of each point, the points of one stripe consecutive and
            in order along it. Errors of neighbouring points along a stripe are correlated
            (texture, dirt and speckle move the stripe's centre over several pixels); the
            covariance then takes that in: per stripe, the weighted residuals' variogram
            gives them an exponential correlation ``rho^|i - j|``, the covariance is the
            sandwich ``A^-1 J^T W^1/2 C W^1/2 J A^-1`` with ``A = J^T W J`` (never less
            than the uncorrelated ``s^2 A^-1``), widened as Student's t for the few
            independent points it rests on (``_correlated_covariance``).
        bias_mm: (N,) or (K, N): patterns of systematic radial errors the data may carry
            (such as blur on curved stripes, or one stripe's centre shifted as a whole), of
            unknown size up to these, independent of each other; the fit's response to
            each, ``A^-1 J^T W b``, is added to the covariance as one more standard deviation.

    Returns:
        The fit.
    """
    x = np.asarray(points_mm, dtype=np.float64)
    centroid = x.mean(axis=0)
    d = unit(direction0)
    p = np.asarray(point0_mm, dtype=np.float64)
    r = float(radius0_mm)
    n_par = 4 if radius_fixed else 5
    k_huber = None
    w0 = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64) / np.mean(weights)
    s0 = np.sqrt(w0)
    for it in range(iterations):
        p, e1, e2, res, jac = _linearise(x, centroid, p, d, r, n_par)
        if it in (0, 2):  # the robust scale settles once the start's gross error is gone
            z = res * s0
            mad = 1.4826 * median(np.abs(z - median(z)))
            k_huber = 1.345 * max(mad, 1e-6 * max(r, 1.0), 1e-9)
        w = w0 * _huber_weights(res * s0, k_huber)
        jw = jac.T * w
        # OpenCV's solver: a quarter of numpy's per-call cost on a 4x4 or 5x5 system; least
        # squares (SVD) when the normal matrix is singular (points that do not fix the axis).
        normal, rhs = jw @ jac, -(jw @ res)[:, None]
        ok, step = cv2.solve(normal, rhs, flags=cv2.DECOMP_CHOLESKY)
        if not ok:
            _, step = cv2.solve(normal, rhs, flags=cv2.DECOMP_SVD)
        step = step.ravel()
        d = unit(d + step[0] * e1 + step[1] * e2)
        p = p + step[2] * e1 + step[3] * e2
        if not radius_fixed:
            r += float(step[4])
        # Converged far below the measurement's uncertainty (6e-4 deg, 1e-3 mm: a fiftieth of
        # the accuracy targets; the robust reweighting converges linearly, so what is left
        # after a step is of the order of that step).
        if it >= 2 and max(abs(step[0]), abs(step[1])) < 1e-5 and np.abs(step[2:]).max() < 1e-3:
            break

    p, _, _, res, jac = _linearise(x, centroid, p, d, r, n_par)
    w = w0 * _huber_weights(res * s0, k_huber)
    dof = max(1, len(x) - n_par)
    s2 = float(np.sum(w * res * res)) / dof
    a_inv = cv2.invert((jac * w[:, None]).T @ jac, flags=cv2.DECOMP_SVD)[1]  # a pseudo-inverse
    cov = s2 * a_inv
    if runs is not None:
        # The larger of each variance, with the correlated errors' correlations between the
        # parameters; their scatter is known from few independent points: widened as
        # Student's t does.
        cov_runs, independent = _correlated_covariance(jac, res, w, runs, a_inv)
        sd_runs = np.sqrt(np.maximum(np.diag(cov_runs), 1e-300))
        sd = np.sqrt(np.maximum(np.diag(cov), np.diag(cov_runs)))
        cov = cov_runs / np.outer(sd_runs, sd_runs) * np.outer(sd, sd) * student_factor(independent - n_par) ** 2
    scatter = cov
    if bias_mm is not None:
        shifts = a_inv @ (jac.T @ (w * np.atleast_2d(bias_mm)).T)  # (n_par, K)
        cov = cov + shifts @ shifts.T
    var = np.diag(cov)
    kept = w > 0.5 * w0
    return CylinderFit(
        point_mm=p,
        direction=d,
        radius_mm=r,
        rms_mm=float(np.sqrt(np.mean(res[kept] ** 2))) if kept.any() else float("nan"),
        direction_sigma_deg=math.degrees(math.sqrt(max(0.0, var[0] + var[1]))),
        position_sigma_mm=math.sqrt(max(0.0, var[2] + var[3])),
        residuals_mm=res,
        radius_sigma_mm=0.0 if radius_fixed else math.sqrt(max(0.0, var[4])),
        covariance=cov,
        scatter_covariance=scatter,
    )


def _correlated_covariance(jac: np.ndarray, res: np.ndarray, w: np.ndarray, runs: np.ndarray,
                           a_inv: np.ndarray) -> tuple[np.ndarray, float]:
    """The fit's covariance for errors correlated along each run (stripe), and the
    effective number of independent points behind it.

    A fit absorbs the slow part of correlated errors (a stripe's mean offset moves the axis
    instead), so the residuals' own variance and autocorrelation understate them. Their
    variogram does not: ``g(k) = mean((z[i + k] - z[i])^2) / 2`` of the weighted residuals
    ``z`` is blind to an offset, and for errors of variance ``s^2`` and exponential
    correlation ``rho^|i - j|`` it is ``s^2 (1 - rho^k)``. Its first lag and its mean over
    longer lags (up to a third of the run) give ``rho`` and ``s^2`` (``_exponential_rho``).
    The covariance is the sandwich
    ``A^-1 U^T C U A^-1`` with ``C = s^2 rho^|i - j|`` per run, ``U = W^1/2 J`` and
    ``A^-1`` the normal matrix' inverse. A run of ``n`` points so correlated holds about
    ``n (1 - rho) / (1 + rho)`` independent ones.
    """
    z = np.sqrt(w) * res
    u = jac * np.sqrt(w)[:, None]
    bounds = np.flatnonzero(np.diff(runs)) + 1
    meat = np.zeros((jac.shape[1], jac.shape[1]))
    independent = 0.0
    for zr, ur in zip(np.split(z, bounds), np.split(u, bounds)):
        n = len(zr)
        top = n // 3
        if top < 2:
            meat += float(zr @ zr) / max(n, 1) * ur.T @ ur
            independent += n
            continue
        # The first step, and a few of the longer lags (a third of the run at most); the
        # exponential model through both gives rho and the sill.
        lags = np.arange(max(2, top // 2), top + 1, max(1, (top - top // 2) // 3))
        g = _semivariances(zr, (1, *lags.tolist()))
        g1 = float(g[0])
        rho = _exponential_rho(float(g[1:].mean()) / max(g1, 1e-300), lags)
        sill = g1 / (1 - rho)
        # U^T R U for R = rho^|i - j|, through the running sums a_i = sum_{j<i} rho^(i-j) u_j.
        a = _decaying_sums(ur, rho)
        cross = ur.T @ a
        meat += sill * (ur.T @ ur + cross + cross.T)
        independent += n * (1 - rho) / (1 + rho)
    return a_inv @ meat @ a_inv, independent


def _exponential_rho(ratio: float, lags: np.ndarray, top: float = 0.98) -> float:
    """The ``rho`` of an exponential correlation whose variogram's mean over ``lags``, over
    its first lag, is ``ratio``: ``mean_k (1 - rho^k) / (1 - rho) = ratio`` (rising from 1
    at ``rho = 0``), within [0, ``top``] (interpolated on a fine grid of ``rho``)."""
    rho, model = _exponential_grid(tuple(int(k) for k in lags), top)
    return float(np.interp(ratio, model, rho))


@functools.lru_cache(maxsize=256)
def _exponential_grid(lags: tuple[int, ...], top: float) -> tuple[np.ndarray, np.ndarray]:
    """``_exponential_rho``'s grid of ``rho`` and its model's ratio at each (the same lags
    recur for stripes of the same length)."""
    rho = np.linspace(0.0, top, 197)
    return rho, np.mean((1 - rho[:, None] ** np.array(lags)[None, :]) / (1 - rho[:, None]), axis=1)


def variogram_model(z: np.ndarray) -> tuple[float, float, float]:
    """White noise plus exponentially correlated errors along a sequence: ``(n0, c, rho)``.

    The variogram ``n0 + c (1 - rho^k)`` nearest (least squares, ``n0, c >= 0``) to that of
    ``z`` at about eight lags from 1 to a third of its length, ``rho`` on a grid within
    [0.02, 0.98] (or ``rho = 0``, white noise alone, when that is nearer): ``n0`` the white
    part's variance, ``c`` the correlated part's and ``rho`` its correlation from one
    sample to the next.

    Args:
        z: (N,) the sequence, N >= 6.
    """
    lags, rho, x, xc, sxx, xx = _variogram_grid(len(z))
    g = _semivariances(z, lags)
    # Least squares for every rho at once: g ~ n0 + c x, x = 1 - rho^k.
    gm = float(g.mean())
    c = (xc @ (g - gm)) / sxx
    n0 = gm - c * x.mean(axis=1)
    alone = n0 < 0  # no white part: the correlated one alone
    c = np.where(alone, (x @ g) / xx, c)
    n0 = np.where(alone, 0.0, n0)
    sse = np.where(c >= 0, (((n0[:, None] + c[:, None] * x) - g) ** 2).sum(axis=1), np.inf)
    k = int(np.argmin(sse))
    if not sse[k] < float(np.sum((g - gm) ** 2)):
        return gm, 0.0, 0.0
    return float(n0[k]), float(c[k]), float(rho[k])


@functools.lru_cache(maxsize=256)
def _variogram_grid(n: int) -> tuple[tuple[int, ...], np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``variogram_model``'s lags for a sequence of ``n`` and its grid of ``rho``, with the
    model's ``1 - rho^k`` there and the sums its least squares take of them."""
    lags = tuple(int(k) for k in np.unique(np.round(np.geomspace(1, n // 3, 8)).astype(int)))
    rho = np.linspace(0.02, 0.98, 49)
    x = 1 - rho[:, None] ** np.array(lags)[None, :]
    xc = x - x.mean(axis=1, keepdims=True)
    return lags, rho, x, xc, (xc * xc).sum(axis=1), (x * x).sum(axis=1)


def _semivariances(z: np.ndarray, lags: tuple[int, ...]) -> np.ndarray:
    """The variogram of a sequence at ``lags``: ``g(k) = mean((z[i + k] - z[i])^2) / 2``."""
    ahead, behind, lag_of_pair, pairs = _lag_pairs(len(z), lags)
    step = z[ahead] - z[behind]
    return 0.5 * np.bincount(lag_of_pair, weights=step * step, minlength=len(lags)) / pairs


@functools.lru_cache(maxsize=1024)
def _lag_pairs(n: int, lags: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every pair of samples ``(i + k, i)`` of a sequence of ``n`` at each lag ``k``, which
    lag each is at, and how many pairs each lag has."""
    k = np.array(lags)
    return (np.concatenate([np.arange(lag, n) for lag in lags]), np.concatenate([np.arange(n - lag) for lag in lags]),
            np.repeat(np.arange(len(lags)), n - k), n - k)


def _decaying_sums(u: np.ndarray, rho: float) -> np.ndarray:
    """``a_i = sum_{j < i} rho^(i - j) u_j`` for the rows of ``u`` (an exponential filter,
    ``a_i = rho (a_(i-1) + u_(i-1))``), by cumulative sums over chunks short enough that
    ``rho^-chunk`` stays within 1e100."""
    out = np.zeros_like(u)
    if rho < 1e-6:
        return out
    chunk = int(min(128, max(2, 100 / -math.log10(rho)))) if rho < 1 else 128
    carry = np.zeros(u.shape[1])
    for start in range(0, len(u), chunk):
        block = u[start:start + chunk]
        k = np.arange(len(block))
        scaled = block * (rho ** -k.astype(float))[:, None]
        before = np.cumsum(scaled, axis=0) - scaled  # the sums over m < k
        out[start:start + len(block)] = (rho ** k)[:, None] * (carry + before)
        carry = rho * (out[start + len(block) - 1] + block[-1])  # a at the next chunk's start
    return out


def student_factor(dof: float, z: float = 1.96) -> float:
    """Student's t quantile over the normal one at the same level (``z``), for ``dof``
    degrees of freedom (Cornish-Fisher expansion, within 1 % from 3 dof on): how much wider
    an interval must be when its standard deviation is itself estimated from few data."""
    v = max(float(dof), 1.0)
    t = z + (z**3 + z) / (4 * v) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * v * v)
    return t / z


def _linearise(x: np.ndarray, centroid: np.ndarray, p: np.ndarray, d: np.ndarray, r: float, n_par: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Radial residuals and their Jacobian about the axis ``(p, d)``.

    ``p`` is first slid along the axis to the foot of the data's centroid, so that the
    position offsets (and their covariance) refer to the middle of the data. The
    parameters are two small rotations of ``d`` toward ``e1``, ``e2``, two offsets of
    ``p`` along ``e1``, ``e2``, and the radius.

    Returns:
        ``(p, e1, e2, residuals (N,), jacobian (N, n_par))``.
    """
    p = p + ((centroid - p) @ d) * d
    e1, e2 = perpendicular_basis(d)
    # Coordinates in the frame (e1, e2, d): the radial direction is (a, b) / rho there.
    abz = (x - p) @ np.stack([e1, e2, d], axis=1)
    a, b, along = abz.T
    rho = np.hypot(a, b)
    inv = 1.0 / np.maximum(rho, 1e-12)
    ue1, ue2 = a * inv, b * inv
    cols = [-along * ue1, -along * ue2, -ue1, -ue2]
    if n_par == 5:
        cols.append(np.full(len(x), -1.0))
    return p, e1, e2, rho - r, np.stack(cols, axis=1)


def _huber_weights(res: np.ndarray, k: float) -> np.ndarray:
    a = np.abs(res)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
