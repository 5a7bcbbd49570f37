"""The joint refinement of a calibration: camera, target poses and light planes together.

Every observation enters once, in its own units: the target's points (checkerboard corners
or circle centres, pixels) observe the camera and the view's target pose; the stripe's
points on a plane view's target (their ray meets the target's plane there) observe that
light plane, through the same camera and pose. scipy's ``least_squares`` (trust region
reflective, Huber's loss beyond ``HUBER`` sigmas so that a stray point cannot pull the fit;
the Jacobian by finite differences grouped by its structure: one evaluation gives a pose's
column for every view, a plane's for every plane) minimises them all, each residual divided
by its own scatter (re-read from the residuals, per kind and per plane). Its result is the calibration and its
covariance: ``s^2 (J^T J)^-1`` at the solution, widened where the covariance clustered by
view (errors a view's points share) is larger, in the parameters ``fx fy cx cy`` (px),
the distortion's free terms, and per plane its normal's two small turns (rad) and its
offset (mm). ``vision.calibration.quality`` carries that to what the station acts on.

The distortion model is chosen from the views: ``k1 k2 p1 p2``, and ``k3`` only where
Schwarz's criterion (BIC) says the views support it. The tangential terms are always
fitted: left out where a lens has them (a criterion can find them not worth their
parameters on a few views), the principal point takes their place and turns the camera
frame by several of its own standard deviations. Within the radius the views reach the
model is constrained; beyond it, extrapolated (a sixth-order term as it likes), which the
planes' step reports when a stripe lies out there.
Views whose residuals are far above the others' (more than 3 times
the median view's RMS, and above 2 sigma) are left out and named.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.optimize import least_squares

from vision.calibration import Camera, LightPlane
from vision.geometry import perpendicular_basis
from vision.calibration.targets import CalibrationRefused, Target, ellipse_centres

MODELS = {"k1 k2 p1 p2": (0, 1, 2, 3), "k1 k2 p1 p2 k3": (0, 1, 2, 3, 4)}
OUTLIER_VIEW = 3.0  # a view this many times the median view's RMS (and above 2 sigma) is left out


@dataclass
class View:
    """One view of the target.

    Attributes:
        name: The image's name.
        ids: (M,) indices of the target points seen (into ``Target.points()``).
        points_px: (M, 2) where they were seen.
        R, t_mm: The target's pose in the camera frame (a starting value; refined).
        plane: The light plane whose stripe crosses the target, or None (a camera view).
        stripe_px: (K, 2) the stripe's centre points on white, clear of the target's marks.
    """

    name: str
    ids: np.ndarray
    points_px: np.ndarray
    R: np.ndarray
    t_mm: np.ndarray
    plane: str | None = None
    stripe_px: np.ndarray | None = None


@dataclass(frozen=True)
class Refinement:
    """A refined calibration and what it knows of itself.

    Attributes:
        camera: The refined camera.
        planes: The refined light planes, in the order given.
        model: The distortion model chosen (a key of ``MODELS``).
        covariance: Covariance of ``parameter_names`` (the camera's and the planes' parameters).
        parameter_names: ``fx fy cx cy``, the free distortion terms, then per plane
            ``NAME.turn1 NAME.turn2 NAME.offset``.
        views: The views used, refined (poses), with their RMS in sigmas.
        view_rms: Per view used, its residuals' RMS (pixels for the target, mm for the stripe).
        dropped: Views left out, with why.
        target_rms_px: The target points' reprojection RMS (image distance) over the views used.
        plane_rms_mm: Per plane, its stripe points' RMS distance from it.
        model_note: Why the distortion model is the one it is.
        target_residuals_px: (N, 2) the target points' residuals over the views used.
        stripe_residuals_mm: Per plane, its stripe points' distances from it.
        view_sigmas: Per view used, its residuals' RMS in their sigmas (all kinds).
    """

    camera: Camera
    planes: tuple[LightPlane, ...]
    model: str
    covariance: np.ndarray
    parameter_names: tuple[str, ...]
    views: list[View]
    view_rms: dict[str, float]
    dropped: dict[str, str]
    target_rms_px: float
    plane_rms_mm: dict[str, float]
    model_note: str
    target_residuals_px: np.ndarray
    stripe_residuals_mm: dict[str, np.ndarray]
    view_sigmas: dict[str, float]

    def perturbed(self, delta: np.ndarray) -> tuple[Camera, tuple[LightPlane, ...]]:
        """The camera and planes moved by ``delta`` in ``parameter_names`` (for propagation)."""
        free = MODELS[self.model]
        cam = _camera_with(self.camera, delta[:4 + len(free)], free, base=True)
        planes = []
        for k, p in enumerate(self.planes):
            a, b, c = delta[4 + len(free) + 3 * k: 7 + len(free) + 3 * k]
            planes.append(_plane_with(p, a, b, c))
        return cam, tuple(planes)


def _camera_with(camera: Camera, x: np.ndarray, free: tuple[int, ...], *, base: bool = False) -> Camera:
    """The camera with ``x = fx fy cx cy (free distortion terms)``; ``base``: x is added."""
    K = camera.matrix.copy() if base else np.eye(3)
    dist = camera.distortion.copy() if base else np.zeros(5)
    if base:
        K[0, 0] += x[0]
        K[1, 1] += x[1]
        K[0, 2] += x[2]
        K[1, 2] += x[3]
        dist[list(free)] += x[4:]
    else:
        K[0, 0], K[1, 1], K[0, 2], K[1, 2] = x[:4]
        dist[list(free)] = x[4:]
    return Camera(camera.width, camera.height, K, dist)


def _plane_with(plane: LightPlane, a: float, b: float, c: float) -> LightPlane:
    """``plane`` with its normal turned by ``a, b`` (rad, about its perpendicular basis) and
    its offset moved by ``c`` mm."""
    e1, e2 = perpendicular_basis(plane.normal)
    n = plane.normal + a * e1 + b * e2
    n = n / np.linalg.norm(n)
    d = plane.offset_mm + c
    return replace(plane, normal=n, point=n * d)


def _target_model(target: Target, camera: Camera, R: np.ndarray, t: np.ndarray, pts: np.ndarray,
                  radius_mm: float) -> np.ndarray:
    if target.circles:
        return ellipse_centres(camera, R, t, pts, radius_mm)
    return camera.project(pts @ R.T + t)


def refine(camera: Camera, target: Target, views: list[View], planes: tuple[LightPlane, ...] = (), *,
           circle_radius_mm: float = 0.0, prior: tuple[np.ndarray, np.ndarray, str] | None = None,
           model: str | None = None) -> Refinement:
    """Refine camera, target poses and light planes together (see the module docstring).

    Args:
        camera: Starting camera (OpenCV's calibration, or the camera file's).
        target: The target seen in every view.
        views: Camera views and plane views (``View.plane`` set), with starting poses.
        planes: Starting light planes (per-plane fits); each plane view names one of them.
        circle_radius_mm: The circles' radius on a circle-grid target (their images' centres).
        prior: ``(mean, covariance, model)`` of the camera's parameters from an earlier
            calibration of it (``calibrate camera``): they enter as observations, and the
            model is kept.
        model: The distortion model to use; None chooses it (see the module docstring).

    Raises:
        CalibrationRefused: the refinement leaves a parameter undetermined.
    """
    if prior is not None:
        model = prior[2]
    if model is None:
        return _choose_model(camera, target, views, planes, circle_radius_mm)
    kept = list(views)
    dropped: dict[str, str] = {}
    for attempt in range(4):
        result = _solve(camera, target, kept, planes, circle_radius_mm, prior, model)
        worst = _outlier_views(result) if attempt < 3 else {}  # at most three rounds of leaving out
        if not worst:
            break
        for name, why in worst.items():
            dropped[name] = why
        kept = [v for v in kept if v.name not in worst]
        camera, planes = result.camera, result.planes
    return replace(result, dropped=dropped)


def _choose_model(camera, target, views, planes, circle_radius_mm) -> Refinement:
    fits = {name: refine(camera, target, views, planes, circle_radius_mm=circle_radius_mm, model=name)
            for name in MODELS}
    notes = [f"the views reach {100 * reach_fraction(camera, views):.0f} % of the way to the image corners "
             "(beyond, the distortion is extrapolated)"]
    # Schwarz's criterion, the residuals in sigmas of the fullest model (one scale for all).
    full = fits[list(fits)[-1]]
    bic = {}
    for name, f in fits.items():
        chi2 = float(np.sum(f.target_residuals_px ** 2)) / (full.target_rms_px ** 2 / 2)  # per coordinate
        n = f.target_residuals_px.size
        for p, d in f.stripe_residuals_mm.items():
            chi2 += float(np.sum(d ** 2)) / full.plane_rms_mm[p] ** 2
            n += d.size
        bic[name] = chi2 + len(MODELS[name]) * math.log(n)
    best = min(bic, key=bic.get)
    notes.append(f"distortion {best} (BIC " + ", ".join(f"{k}: {v - bic[best]:+.0f}" for k, v in bic.items()) + ")")
    return replace(fits[best], model_note="; ".join(notes))


def _dominating(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest covariance no less than either ``a`` or ``b`` in every direction: in
    ``a``'s whitened frame, ``b``'s eigenvalues raised to 1 where below."""
    L = np.linalg.cholesky(a)
    Li = np.linalg.inv(L)
    lam, V = np.linalg.eigh(Li @ b @ Li.T)
    return L @ (V * np.maximum(lam, 1.0)) @ V.T @ L.T


def _design_effect(per_view: list[np.ndarray]) -> float:
    """How much a plane's stripe points, grouped by view, count for less than independent
    points: a stripe's error on one target pose is partly shared by all its points (the
    target's print, its flatness, the stripe's profile on it), seen as view means that
    scatter more than the points' own scatter explains. Kish's design effect
    ``1 + (n - 1) rho``, the intra-view correlation ``rho`` from the variance components."""
    if len(per_view) < 2:
        return 1.0
    n = np.array([len(d) for d in per_view], float)
    means = np.array([d.mean() for d in per_view])
    within = float(np.mean([d.var(ddof=1) for d in per_view if len(d) > 1]))
    between = max(0.0, float(means.var(ddof=1)) - within * float(np.mean(1 / n)))
    rho = between / max(between + within, 1e-18)
    return 1.0 + (float(n.mean()) - 1.0) * rho


def reach_fraction(camera: Camera, views: list[View]) -> float:
    """How far toward the image corners the views' target points reach (1: the corners)."""
    corner = math.hypot(camera.width / 2, camera.height / 2)
    centre = camera.matrix[:2, 2]
    return max(float(np.linalg.norm(v.points_px - centre, axis=1).max()) for v in views) / corner


def on_target(camera: Camera, R: np.ndarray, t_mm: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """Where the rays through image points meet a target of pose ``(R, t_mm)``: (N, 3),
    camera frame, mm."""
    rays = np.column_stack([camera.undistort(uv_px), np.ones(len(uv_px))])
    n = R[:, 2]
    return rays * ((n @ t_mm) / (rays @ n))[:, None]


def _stripe_distances(camera: Camera, view: View, plane: LightPlane) -> np.ndarray:
    """The stripe points' distances from the light plane, where their rays meet the target."""
    return on_target(camera, view.R, view.t_mm, view.stripe_px) @ plane.normal - plane.offset_mm


def _outlier_views(f: Refinement) -> dict[str, str]:
    """Views whose residuals are far above the others' (in sigmas)."""
    rms = f.view_sigmas
    if len(rms) < 4:
        return {}
    med = float(np.median(list(rms.values())))
    return {name: f"residuals {r:.1f} sigma RMS, {r / med:.1f} x the median view's" for name, r in rms.items()
            if r > OUTLIER_VIEW * med and r > 2.0}


HUBER = 3.0  # residuals beyond this many sigmas count linearly (a stray point cannot pull the fit)


def _solve(camera: Camera, target: Target, views: list[View], planes: tuple[LightPlane, ...],
           circle_radius_mm: float, prior, model: str) -> Refinement:
    free = MODELS[model]
    n_cam = 4 + len(free)
    n_views = len(views)
    plane_names = [p.name for p in planes]
    pts = target.points()
    K0, d0 = camera.matrix, camera.distortion
    x_cam0 = np.concatenate([[K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2]], d0[list(free)]])
    if prior is not None:
        mean, cov = prior[0], prior[1]
        prior_w = np.linalg.cholesky(np.linalg.inv(cov))  # (x - mean) @ L: unit-variance residuals
    dist_fixed = d0.copy()
    dist_fixed[[i for i in range(5) if i not in free]] = 0.0
    base_cam = Camera(camera.width, camera.height, K0, dist_fixed)
    poses0 = [np.concatenate([cv2.Rodrigues(v.R)[0].ravel(), v.t_mm]) for v in views]
    x = np.concatenate([x_cam0, *poses0, np.zeros(3 * len(planes))])
    o_pose, o_plane = n_cam, n_cam + 6 * n_views
    # Scatter of each kind of residual: a guess to start, re-read from the residuals.
    sigma = {"px": 0.1, **{p: 0.05 for p in plane_names}}

    def unpack(x):
        cam = _camera_with(base_cam, x[:n_cam], free)
        poses = x[o_pose:o_plane].reshape(n_views, 6)
        pl = tuple(_plane_with(p, *x[o_plane + 3 * k:o_plane + 3 * k + 3]) for k, p in enumerate(planes))
        return cam, poses, pl

    def parts(x):
        """Per view, its target residuals (px, (M, 2)) and its stripe distances (mm, or None)."""
        cam, poses, pl = unpack(x)
        out = []
        for v, pose in zip(views, poses):
            R = cv2.Rodrigues(pose[:3])[0]
            tr = _target_model(target, cam, R, pose[3:], pts[v.ids], circle_radius_mm) - v.points_px
            sd = None
            if v.plane is not None:
                sd = _stripe_distances(cam, replace(v, R=R, t_mm=pose[3:]), pl[plane_names.index(v.plane)])
            out.append((tr, sd))
        return out

    def residuals(x):
        out = []
        for v, (tr, sd) in zip(views, parts(x)):
            out.append(tr.ravel() / sigma["px"])
            if sd is not None:
                out.append(sd / sigma[v.plane])
        if prior is not None:
            out.append((x[:n_cam] - mean) @ prior_w)
        return np.concatenate(out)

    # Finite-difference steps; the structure lets one evaluation give a column for every
    # view (a pose touches only its view's rows) and every plane (only its stripes' rows).
    step = np.concatenate([[1e-3] * 4, [1e-6] * len(free), np.tile([1e-6] * 3 + [1e-3] * 3, n_views),
                           np.tile([1e-7, 1e-7, 1e-4], len(planes))])
    rows_of_view, row = [], 0
    for v in views:
        n = 2 * len(v.ids) + (0 if v.plane is None else len(v.stripe_px))
        rows_of_view.append(slice(row, row + n))
        row += n
    plane_of_view = [None if v.plane is None else plane_names.index(v.plane) for v in views]

    def jacobian(x, r0):
        J = np.zeros((len(r0), len(x)))
        for i in range(n_cam):
            dx = np.zeros(len(x))
            dx[i] = step[i]
            J[:, i] = (residuals(x + dx) - r0) / step[i]
        for j in range(6):
            dx = np.zeros(len(x))
            dx[o_pose + j:o_plane:6] = step[o_pose + j]
            col = (residuals(x + dx) - r0) / step[o_pose + j]
            for k, rows in enumerate(rows_of_view):
                J[rows, o_pose + 6 * k + j] = col[rows]
        for j in range(3 if planes else 0):
            dx = np.zeros(len(x))
            dx[o_plane + j::3] = step[o_plane + j]
            col = (residuals(x + dx) - r0) / step[o_plane + j]
            for k, rows in enumerate(rows_of_view):
                if plane_of_view[k] is not None:
                    J[rows, o_plane + 3 * plane_of_view[k] + j] = col[rows]
        return J

    last: dict[bytes, np.ndarray] = {}  # the residuals at the point least_squares asks the Jacobian of

    def cached_residuals(x):
        r = residuals(x)
        last.clear()
        last[x.tobytes()] = r
        return r

    def solve(x, loss="huber"):
        """``loss`` (Huber's at ``HUBER`` sigmas), the trust-region reflective method on the dense
        Jacobian (exact solves: a few hundred parameters), each parameter on the scale of its
        finite-difference step (scaled by the Jacobian's columns instead, a poor start can
        shrink the trust region until the steps stop, far from the optimum)."""
        def jac(x):
            r = last.get(x.tobytes())
            return jacobian(x, residuals(x) if r is None else r)

        return least_squares(cached_residuals, x, jac=jac, loss=loss, f_scale=HUBER, method="trf", tr_solver="exact",
                             x_scale=step, ftol=1e-7, xtol=1e-10, gtol=1e-10, max_nfev=50).x

    # A first solve with guessed scatters, by plain least squares: against a guessed scale
    # most residuals can lie beyond Huber's corner, where least_squares' robust loss gives
    # them no curvature and the steps crawl; each kind's scatter re-read from its residuals;
    # the final solve, robust, weighs them with it.
    x = solve(x, "linear")
    p = parts(x)
    sigma["px"] = max(1e-3, float(np.sqrt(np.mean(np.concatenate([tr for tr, _ in p]) ** 2))))
    for name in plane_names:
        d = [sd for v, (_, sd) in zip(views, p) if v.plane == name]
        if d:
            sigma[name] = max(1e-4, float(np.sqrt(np.mean(np.concatenate(d) ** 2)))) * math.sqrt(_design_effect(d))
    x = solve(x)
    r = residuals(x)
    J = jacobian(x, r)
    w = np.where(np.abs(r) <= HUBER, 1.0, HUBER / np.maximum(np.abs(r), 1e-12))  # Huber's weights
    A = J.T @ (w[:, None] * J)
    s2 = float(np.sum(w * r * r)) / max(1, len(r) - len(x))
    try:
        cov_all = np.linalg.inv(A) * max(s2, 1.0)
    except np.linalg.LinAlgError:
        raise CalibrationRefused("the views leave the calibration undetermined; add views at other poses") from None
    if not np.isfinite(cov_all).all() or np.linalg.cond(A) > 1e18:
        raise CalibrationRefused("the views leave the calibration undetermined; add views at other poses")
    keep = np.r_[0:n_cam, o_plane:len(x)]
    # Errors a view's points share (the print, the blur of a circle's edge, JPEG's blocks)
    # are not independent: the covariance clustered by view (each view's score, the prior
    # its own cluster) shows where they count for more, and the covariance used is never
    # less than either.
    A_inv = np.linalg.inv(A)
    scores = [J[rows].T @ (w[rows] * r[rows]) for rows in rows_of_view]
    if prior is not None:
        scores.append(J[row:].T @ (w[row:] * r[row:]))
    G = np.array(scores)
    clustered = A_inv @ (G.T @ G) @ A_inv * len(G) / max(1, len(G) - 1)
    cov = _dominating(cov_all[np.ix_(keep, keep)], clustered[np.ix_(keep, keep)])
    names = ("fx", "fy", "cx", "cy", *(("k1", "k2", "p1", "p2", "k3")[i] for i in free),
             *(f"{p}.{q}" for p in plane_names for q in ("turn1", "turn2", "offset")))
    cam, poses, pl = unpack(x)
    p = parts(x)
    refined_views, view_rms, view_sigmas = [], {}, {}
    for v, pose, (tr, sd), rows in zip(views, poses, p, rows_of_view):
        refined_views.append(replace(v, R=cv2.Rodrigues(pose[:3])[0], t_mm=pose[3:].copy()))
        view_sigmas[v.name] = float(np.sqrt(np.mean(r[rows] ** 2)))
        view_rms[v.name] = float(np.sqrt(np.mean(np.sum(tr ** 2, axis=1))))
    stripes = {n: np.concatenate([sd for v, (_, sd) in zip(views, p) if v.plane == n]) for n in plane_names
               if any(v.plane == n for v in views)}
    return Refinement(cam, pl, model, cov, names, refined_views, view_rms, {},
                      float(np.sqrt(np.mean(np.sum(np.concatenate([tr for tr, _ in p]) ** 2, axis=1)))),
                      {n: sigma[n] for n in plane_names}, "",
                      np.concatenate([tr for tr, _ in p]), stripes, view_sigmas)
