"""Calibration from images: the camera (checkerboard, OpenCV/Zhang, 5 distortion
coefficients) and each light plane (its stripe on a flat target whose pose the same
checkerboard gives, at three or more poses; RANSAC then SVD), as the 1984 CMU sensor and
the Ciclop/Horus scanner do."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from vision.calibration import Calibration, Camera, LightPlane
from vision.geometry import angle_between_deg, perpendicular_basis, unit
from vision.planner import Tolerance
from vision.stripes import detect_stripes
from vision.calibration.quality import coverage, coverage_advice, predicted_misalignment, stripe_points_mm
from vision.calibration.refine import MODELS, Refinement, View, on_target, reach_fraction, refine
from vision.calibration.sheet import MIN_POSES, fit_sheet, sheet_spread
from vision.calibration.targets import CalibrationRefused, Target, read_circle_radius_mm


@dataclass(frozen=True)
class CameraCalibration:
    """A camera calibrated from views of a target.

    Attributes:
        camera: The camera (the joint refinement's, see ``vision.calibration.refine``).
        rms_px: The target points' reprojection RMS over the views used.
        per_view_px: Per view used, its reprojection RMS.
        views_used: The views used, in order.
        views_without_target: Views where the target was not found.
        dropped: Views left out by the refinement (residuals far above the others'), with why.
        sigma: Standard deviations of ``fx fy cx cy`` (px) and the free distortion terms.
        refinement: The refinement itself (its covariance, model, poses).
        circle_radius_mm: A circle grid's circles' radius, as read from the views (else 0).
    """

    camera: Camera
    rms_px: float
    per_view_px: list[float]
    views_used: list[str]
    views_without_target: list[str]
    dropped: dict[str, str]
    sigma: dict[str, float]
    refinement: Refinement
    circle_radius_mm: float = 0.0


def calibrate_camera(images: list[tuple[str, np.ndarray]], *, target: Target, drop: tuple[str, ...] = (),
                     min_views: int = 4) -> CameraCalibration:
    """The camera from views of a target: OpenCV's (Zhang's) calibration to start, then the
    joint refinement (``vision.calibration.refine``), which chooses the distortion model the views
    support, fits circle centres where their images really centre, and leaves out views
    that disagree.

    Args:
        images: ``(name, grey image)`` views of the target at varied poses.
        target: The target (a ChArUco board counts in views that show part of it, at least
            ``MIN_CHARUCO_CORNERS`` corners; the others must be wholly in view).
        drop: Names of views to leave out.

    Raises:
        CalibrationRefused: too few views with the target, mixed image sizes, or poses that
            do not constrain the intrinsics (all targets nearly parallel).
    """
    if not images:
        raise CalibrationRefused("no images given")
    shapes = {img.shape for _, img in images}
    if len(shapes) > 1:
        raise CalibrationRefused(f"the images have different sizes: {sorted(shapes)}")
    obj = target.points().astype(np.float32)
    used, found, missing = [], [], []
    for name, img in images:
        if name in drop:
            continue
        seen = target.find(img)
        if seen is None:
            missing.append(name)
        else:
            used.append((name, img))
            found.append(seen)
    if len(used) < min_views:
        raise CalibrationRefused(
            f"the {target.describe()} was found in {len(used)} view(s), {min_views} or more are needed"
            + (f"; not found in: {', '.join(missing)}" if missing else ""))
    h, w = images[0][1].shape[:2]
    found_obj = [obj[ids] for ids, _ in found]
    found_pts = [px.astype(np.float32) for _, px in found]
    # Degenerate views (targets all parallel) are judged under a nominal pinhole camera, not
    # the fit they would spoil: its solution, undetermined, can show any tilts.
    nominal = np.array([[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1.0]])
    normals = [cv2.Rodrigues(cv2.solvePnP(o, c, nominal, None)[1])[0][:, 2] for o, c in zip(found_obj, found_pts)]
    spread = max(angle_between_deg(a, b) for a in normals for b in normals)
    if spread < 10.0:
        raise CalibrationRefused(
            f"the target's poses differ by at most {spread:.1f} deg; tilt it (by 20 deg or more) between views")
    _, K, dist, rvecs, tvecs = cv2.calibrateCamera(found_obj, found_pts, (w, h), None, None)
    start = Camera(w, h, K, dist.ravel()[:5].astype(float))
    poses = [(cv2.Rodrigues(r)[0], t.ravel()) for r, t in zip(rvecs, tvecs)]
    radius = 0.0
    if target.circles:
        radius = float(np.median([read_circle_radius_mm(start, R, t, img, target)
                                  for (R, t), (_, img) in zip(poses, used)]))
    views = [View(name, ids, px, R, t) for (name, _), (ids, px), (R, t) in zip(used, found, poses)]
    ref = refine(start, target, views, circle_radius_mm=radius)
    names = [v.name for v in ref.views]
    sd = np.sqrt(np.diag(ref.covariance))
    sigma = {n: float(v) for n, v in zip(ref.parameter_names, sd)}
    return CameraCalibration(ref.camera, ref.target_rms_px, [ref.view_rms[n] for n in names], names, missing,
                             ref.dropped, sigma, ref, radius)


@dataclass(frozen=True)
class PlaneCalibration:
    """One light plane from its stripe on the target (before the joint refinement).

    Attributes:
        plane: The plane (RANSAC, then SVD on the inliers).
        rms_mm: The inliers' RMS distance from it.
        inliers, points: Stripe points kept, and found.
        poses: Views used.
        views: Those views, for the joint refinement (their stripe points the inliers).
        problems: Views not used, with why.
    """

    plane: LightPlane
    rms_mm: float
    inliers: int
    points: int
    poses: int
    views: list[View]
    problems: list[str]


def _pose(camera: Camera, target: Target, ids: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    ok, rvec, tvec = cv2.solvePnP(target.points()[ids], px, camera.matrix, camera.distortion,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    return (cv2.Rodrigues(rvec)[0], tvec.ravel()) if ok else None


def _onto_board(camera: Camera, R: np.ndarray, t_mm: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """Image points back-projected onto the target: (N, 3) in the target's frame, mm (z = 0)."""
    return (on_target(camera, R, t_mm, uv_px) - t_mm) @ R


LIT_ONLY_OPENING_PX = 9  # wider than a stripe, narrower than a target's squares and circles
LIT_ONLY_CLEAR_PX = 8.0  # target points this near the stripe's line (beyond its half width) are not used, lit-only


def _stripe_line(camera: Camera, centre_px: np.ndarray, shape: tuple[int, int], seed: int = 0):
    """The straight line a stripe makes on a flat target (in undistorted coordinates), by
    RANSAC through its centre points: which points are on it (within 1.5 px), and the line
    drawn across the whole image (distorted pixels), where the stripe may be too faint to
    detect (on black squares) but still there."""
    xy = camera.undistort(centre_px)
    f = float(camera.matrix[0, 0])
    rng = np.random.default_rng(seed)
    best = np.zeros(len(xy), bool)
    for _ in range(100):
        a, b = xy[rng.choice(len(xy), 2, replace=False)]
        d = b - a
        if np.linalg.norm(d) < 1e-9:
            continue
        n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        inl = np.abs((xy - a) @ n) * f < 1.5
        if inl.sum() > best.sum():
            best = inl
    p0 = xy[best].mean(axis=0)
    d = np.linalg.svd(xy[best] - p0)[2][0]
    span = 2.0 * max(shape) / f
    line = camera.distort(p0 + np.linspace(-span, span, 400)[:, None] * d)
    h, w = shape
    inside = np.isfinite(line).all(axis=1) & (line[:, 0] > -w) & (line[:, 0] < 2 * w) & (line[:, 1] > -h) & (line[:, 1] < 2 * h)
    return best, line[inside]


def _stripe_painted_out(lit: np.ndarray, line_px: np.ndarray, band_px: float) -> tuple[np.ndarray, np.ndarray]:
    """A lit view with a band along the stripe's line painted out (inpainted; 0: none), for
    finding the target on it, and the distance (px) of every pixel from the line, to tell
    which target points it covers."""
    poly = [np.rint(line_px).astype(np.int32).reshape(-1, 1, 2)]
    painted = lit
    if band_px > 0:
        mask = np.zeros(lit.shape[:2], np.uint8)
        cv2.polylines(mask, poly, False, 255, thickness=int(np.ceil(band_px)))
        painted = cv2.inpaint(lit, mask, 5, cv2.INPAINT_TELEA)
    centre = np.zeros(lit.shape[:2], np.uint8)
    cv2.polylines(centre, poly, False, 255, 1)
    return painted, cv2.distanceTransform(255 - centre, cv2.DIST_L2, 5)


def target_background(lit: np.ndarray, dark: np.ndarray | None) -> np.ndarray:
    """The target without the stripe: the dark view, or without one the lit view with its
    thin bright lines opened away (the target's squares and circles, wider than the
    opening, stay)."""
    return dark if dark is not None else cv2.morphologyEx(
        lit, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (LIT_ONLY_OPENING_PX,) * 2))


def plane_view(camera: Camera, target: Target, view_name: str, plane: str, lit: np.ndarray,
               dark: np.ndarray | None) -> View | str:
    """One view of the target crossed by a plane's stripe, ready for the plane's fit: the
    target's points and pose, and the stripe's centre points on white, clear of the target's
    marks by the stripe's width (where a mark's edge crosses the stripe it cuts the profile
    and pulls the centre). With a dark view (projector off) the target is found on it and
    the stripe on the difference; without, both on the lit view, the stripe painted out for
    the target and the target points near it left out. Returns why, when it cannot be used."""
    stripes = [s for s in detect_stripes(lit, target_background(lit, dark)) if s.traced]
    if not stripes:
        return f"{view_name}: no stripe"
    centre = np.concatenate([s.centre_px for s in stripes])
    # The stripe's full width at half its peak, either side of each centre point.
    half = np.concatenate([s.normal_px * (s.width_px / 2) for s in stripes])
    if dark is not None:
        seen = target.find(dark)
    else:
        on_line, line = _stripe_line(camera, centre, lit.shape[:2])
        if on_line.sum() < 20:
            return f"{view_name}: no straight stripe"
        centre, half = centre[on_line], half[on_line]
        width = 2 * float(np.median(np.linalg.norm(half, axis=1)))
        # Painted out, the stripe no longer cuts a checkerboard's squares; where a wide band
        # of paint takes circles of a fine grid with it, a band the stripe's width, then the
        # lit view itself (its points on the line are left out below either way).
        seen = None
        for band_px in (2 * width + 5, width + 2, 0):
            painted, distance = _stripe_painted_out(lit, line, band_px)
            seen = target.find(painted)
            if seen is not None:
                break
        if seen is not None:
            ids, px = seen
            xy = np.clip(np.rint(px).astype(int), 0, [lit.shape[1] - 1, lit.shape[0] - 1])
            clear = distance[xy[:, 1], xy[:, 0]] > width / 2 + LIT_ONLY_CLEAR_PX
            seen = (ids[clear], px[clear]) if clear.sum() >= 6 else None
    if seen is None:
        return f"{view_name}: no {target.describe()}"
    ids, px = seen
    pose = _pose(camera, target, ids, px)
    if pose is None:
        return f"{view_name}: the {target.describe()}'s pose cannot be solved"
    R, t0 = pose
    on_board = [_onto_board(camera, R, t0, c) for c in (centre, centre - half, centre + half)]
    margin_mm = np.linalg.norm(on_board[2] - on_board[1], axis=1)
    keep = target.clear_of_marks(camera, R, t0, dark if dark is not None else lit, on_board[0][:, :2], margin_mm)
    size = target.size_mm()
    keep &= (on_board[0][:, 0] > -10) & (on_board[0][:, 0] < size[0] + 10) & \
            (on_board[0][:, 1] > -10) & (on_board[0][:, 1] < size[1] + 10)  # on the target, not beside it
    if keep.sum() < 8:
        return f"{view_name}: the stripe is not on the target's white"
    return View(view_name, ids, px, R, t0, plane, centre[keep])


def calibrate_plane(camera: Camera, views: list[tuple[str, np.ndarray, np.ndarray | None]], *, name: str,
                    beam: str, target: Target, min_poses: int = 3, ransac_mm: float = 0.5,
                    seed: int = 0) -> PlaneCalibration:
    """One light plane from its stripe on the target at several poses, the camera held.

    Each view is ``(name, lit image, dark image or None)``: the target with only this
    projector on, and with it off (``plane_view``). The stripe's centre points are
    back-projected onto the target's plane; a plane is fitted to all of them by RANSAC,
    then refined by SVD on the inliers. ``calibrate_planes`` then refines it with the camera.

    Raises:
        CalibrationRefused: fewer than ``min_poses`` usable views (target or stripe missing),
            or poses that leave the plane undetermined (all stripe points on one line).
    """
    used, problems = [], []
    for view_name, lit, dark in views:
        v = plane_view(camera, target, view_name, name, lit, dark)
        (problems if isinstance(v, str) else used).append(v)
    if len(used) < min_poses:
        raise CalibrationRefused(
            f"plane {name}: {len(used)} usable view(s), {min_poses} or more target poses are needed"
            + (f" ({'; '.join(problems)})" if problems else ""))
    per_view = [on_target(camera, v.R, v.t_mm, v.stripe_px) for v in used]
    pts = np.concatenate(per_view)
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] < 0.05 * sv[0]:
        raise CalibrationRefused(
            f"plane {name}: the stripe points lie on one line; move the target in depth between views")
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(200):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        nrm = np.cross(b - a, c - a)
        if np.linalg.norm(nrm) < 1e-9:
            continue
        nrm = unit(nrm)
        inl = np.abs((pts - a) @ nrm) < ransac_mm
        if best is None or inl.sum() > best.sum():
            best = inl
    # SVD on the inliers, then again on the points within 3.5 robust sigmas of that plane.
    for _ in range(3):
        mean = pts[best].mean(axis=0)
        normal = np.linalg.svd(pts[best] - mean)[2][2]
        dist = np.abs((pts - mean) @ normal)
        best = dist < min(ransac_mm, 3.5 * 1.4826 * float(np.median(dist[best])))
    rms = float(np.sqrt(np.mean(dist[best] ** 2)))
    split = np.cumsum([len(p) for p in per_view])[:-1]
    views_in = [replace(v, stripe_px=v.stripe_px[m]) for v, m in zip(used, np.split(best, split)) if m.sum() >= 8]
    # The sheet's thickness from the views with a dark view: the lit view less an opened
    # one keeps the stripe's core and loses its wings (measured: 0.5-0.9 of the sheet).
    darks = {view_name: (lit, dark) for view_name, lit, dark in views if dark is not None}
    with_dark = [v for v in views_in if v.name in darks]
    spreads = [sheet_spread(camera, normal, v, darks[v.name][0].astype(np.float32) - darks[v.name][1])
               for v in with_dark] if len(with_dark) >= MIN_POSES else []
    sheet = fit_sheet([s for s in spreads if s is not None])
    plane = LightPlane(name, beam, normal, mean, *(sheet or (None,)))
    return PlaneCalibration(plane, rms, int(best.sum()), len(pts), len(used), views_in, problems)


@dataclass(frozen=True)
class PlanesCalibration:
    """Light planes refined with the camera, and what the calibration knows of itself.

    Attributes:
        calibration: Camera and planes, its ``extra["quality"]`` the figures below.
        planes: Each plane's own fit before the joint refinement.
        refinement: The joint refinement.
        quality: ``planes`` (per plane: residual RMS, views, points), ``target_rms_px``,
            ``views_used``, ``dropped``, ``distortion``, ``coverage``, ``predicted``
            (the misalignment's standard deviations at beams of ``beam_radius_mm``), and
            when it is not good enough ``poses_needed`` (about how many poses per plane
            would be, if its sigma falls as 1/sqrt(poses): an upper estimate from few).
        warnings: What the user must know (a beam with one plane, a calibration that is
            not good enough for the tolerances and what views to add).
        good_enough: Whether the station can hold the beams to the tolerances with it:
            every beam of two planes or more, and the calibration alone leaving at most a
            third of each tolerance (one standard deviation).
    """

    calibration: Calibration
    planes: list[PlaneCalibration]
    refinement: Refinement
    quality: dict
    warnings: list[str]
    good_enough: bool = False


def camera_prior(data: dict, camera: Camera) -> tuple[np.ndarray, np.ndarray, str] | None:
    """The camera's parameters and covariance from a camera file's ``quality`` (``calibrate
    camera`` writes it), for the joint refinement; None when the file has none."""
    q = data.get("quality")
    if not isinstance(q, dict) or "covariance" not in q:
        return None
    model = q.get("distortion")
    if model not in MODELS:
        raise CalibrationRefused(f"field 'quality.distortion': expected one of {', '.join(map(repr, MODELS))}, "
                                 f"got {model!r}")
    free = MODELS[model]
    n = 4 + len(free)
    try:
        cov = np.asarray(q["covariance"], dtype=float)
    except (TypeError, ValueError):
        cov = np.zeros(0)
    if cov.shape != (n, n) or not np.isfinite(cov).all() or not np.allclose(cov, cov.T) \
            or np.linalg.eigvalsh(cov).min() <= 0:
        raise CalibrationRefused(f"field 'quality.covariance': expected a finite, symmetric, positive definite "
                                 f"{n}x{n} matrix (fx fy cx cy and the {model} terms)")
    K = camera.matrix
    mean = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera.distortion[list(free)]])
    return mean, cov, model


def camera_quality(cc: CameraCalibration) -> dict:
    """What a camera file stores of its calibration: the figures and the covariance the
    planes' joint refinement takes as the camera's prior."""
    ref = cc.refinement
    n = 4 + len(MODELS[ref.model])
    return {"target_rms_px": cc.rms_px, "views_used": len(cc.views_used), "dropped": cc.dropped,
            "distortion": ref.model, "distortion_note": ref.model_note, "sigma": cc.sigma,
            "parameters": list(ref.parameter_names[:n]), "covariance": ref.covariance[:n, :n].tolist(),
            "circle_radius_mm": cc.circle_radius_mm}


def calibrate_planes(camera: Camera, plane_views: list[tuple[str, str, list[tuple[str, np.ndarray, np.ndarray | None]]]],
                     *, target: Target, prior: tuple[np.ndarray, np.ndarray, str] | None = None,
                     camera_views: list[View] = (), circle_radius_mm: float = 0.0, beam_radius_mm: float = 25.0,
                     tolerance: Tolerance = Tolerance()) -> PlanesCalibration:
    """Light planes (any number, one included) and the camera refined together.

    Each plane is first fitted with the camera held (``calibrate_plane``); then the camera,
    every view's target pose and the planes are refined together (``vision.calibration.refine``), the
    camera either with its prior from ``calibrate camera`` or with its own views
    (``camera_views``, e.g. the guided page's). The covariance is carried to the
    misalignment the station acts on (``vision.calibration.quality``).

    Args:
        plane_views: ``(plane name, beam label, [(view name, lit, dark or None), ...])`` per plane.
        prior: The camera's parameters and covariance (``camera_prior``).
        camera_views: Views of the target alone, with their poses (a ``CameraCalibration``'s).
        circle_radius_mm: A circle grid's circles' radius (0: read from the plane views).
        beam_radius_mm: The beams' radius at which the misalignment's sigma is predicted.
        tolerance: The station's alignment tolerances: the calibration alone must leave the
            misalignment uncertain by at most a third of them, or a warning says what to add.

    Raises:
        CalibrationRefused: a plane's views cannot give it (see ``calibrate_plane``), or
            the views leave the calibration undetermined.
    """
    if not plane_views:
        raise CalibrationRefused("no light plane given")
    names = [n for n, _, _ in plane_views]
    for n in names:
        if names.count(n) > 1:
            raise CalibrationRefused(f"plane {n!r} is given more than once")
    fits = [calibrate_plane(camera, views, name=name, beam=beam, target=target) for name, beam, views in plane_views]
    views = list(camera_views) + [v for f in fits for v in f.views]
    if target.circles and not circle_radius_mm:
        images = {n: lit if dark is None else dark for _, _, vs in plane_views for n, lit, dark in vs}
        circle_radius_mm = float(np.median([read_circle_radius_mm(camera, v.R, v.t_mm, images[v.name], target)
                                            for v in views if v.plane is not None]))
    ref = refine(camera, target, views, tuple(f.plane for f in fits), circle_radius_mm=circle_radius_mm,
                 prior=prior, model=None if prior is not None or camera_views else "k1 k2 p1 p2")
    predicted = predicted_misalignment(ref, beam_radius_mm=beam_radius_mm)
    cov = coverage(ref.camera, ref)
    index = {n: i for i, n in enumerate(ref.parameter_names)}

    centroids = {k: v.mean(axis=0) for k, v in stripe_points_mm(ref).items()}

    def plane_sigmas(name: str) -> dict[str, float]:
        """A plane's standard deviations, the camera's uncertainty included (the joint
        covariance's marginal): its normal's angle (the larger of its two turns), and its
        position along its normal where its stripes were calibrated (where beams cross it)."""
        k = [p.name for p in ref.planes].index(name)
        i = [index[f"{name}.turn1"], index[f"{name}.turn2"], index[f"{name}.offset"]]
        C = ref.covariance[np.ix_(i, i)]
        e1, e2 = perpendicular_basis(ref.planes[k].normal)
        at = centroids[name]
        g = np.array([e1 @ at, e2 @ at, -1.0])  # d(n . at - d) / d(turn1, turn2, offset)
        return {"angle_sigma_deg": math.degrees(float(np.sqrt(np.linalg.eigvalsh(C[:2, :2]).max()))),
                "offset_sigma_mm": float(np.sqrt(g @ C @ g))}

    quality = {
        "planes": {p.name: {"rms_mm": ref.plane_rms_mm.get(p.name, 0.0),
                            "views": sum(v.plane == p.name for v in ref.views),
                            "points": int(sum(len(v.stripe_px) for v in ref.views if v.plane == p.name)),
                            **plane_sigmas(p.name), "sheet_mm": p.sheet_mm, "sheet_sigma_mm": p.sheet_sigma_mm}
                   for p in ref.planes},
        "target_rms_px": ref.target_rms_px, "views_used": len(ref.views), "dropped": ref.dropped,
        "distortion": ref.model, "coverage": cov, "predicted": predicted,
    }
    warnings = []
    good_enough = predicted is not None
    for label in dict.fromkeys(p.beam for p in ref.planes):
        if sum(p.beam == label for p in ref.planes) < 2:
            good_enough = False
            warnings.append(f"beam {label!r} has one light plane: the station cannot measure it (two or more needed)")
    reach = reach_fraction(ref.camera, ref.views)
    corner = math.hypot(ref.camera.width / 2, ref.camera.height / 2)
    for name, pts in stripe_pixels(ref).items():
        beyond = float(np.linalg.norm(pts - ref.camera.matrix[:2, 2], axis=1).max()) / corner
        if beyond > reach:
            warnings.append(f"plane {name}'s stripes reach {100 * beyond:.0f} % of the way to the image corners, the "
                            f"target's points only {100 * reach:.0f} %: the lens' distortion is extrapolated there; "
                            "add views with the target nearer the corners")
    if predicted is not None and (predicted["angle_deg"] > tolerance.angle_deg / 3
                                  or predicted["offset_mm"] > tolerance.offset_mm / 3):
        good_enough = False
        empty = coverage_advice(cov)
        # The planes' poses carry most of it (more camera views barely help): its sigma falls
        # as 1/sqrt(poses), which from few poses overestimates what is needed; computing
        # again with more gives a nearer figure.
        excess = max(predicted["angle_deg"] / (tolerance.angle_deg / 3), predicted["offset_mm"] / (tolerance.offset_mm / 3))
        most = max(f.poses for f in fits)
        quality["poses_needed"] = math.ceil(most * excess ** 2)
        warnings.append(
            f"not good enough for the tolerances ({tolerance.angle_deg:g} deg, {tolerance.offset_mm:g} mm): the calibration alone "
            f"leaves the misalignment uncertain by {predicted['angle_deg']:.3f} deg and {predicted['offset_mm']:.3f} mm "
            f"(one standard deviation; at most a third of the tolerances is needed). Add views"
            + (f" with the target in the image's {', '.join(empty)}" if empty else "")
            + f" and more poses of each plane's target (up to about {quality['poses_needed']} each; compute again as you "
            "add them), tilted and at the depths where the beams are measured")
    extra = {"quality": quality}
    calibration = Calibration(ref.camera, ref.planes, extra)
    return PlanesCalibration(calibration, fits, ref, quality, warnings, good_enough)


def stripe_pixels(ref: Refinement) -> dict[str, np.ndarray]:
    """Per plane, the image points of its calibration stripes."""
    out: dict[str, list[np.ndarray]] = {}
    for v in ref.views:
        if v.plane is not None:
            out.setdefault(v.plane, []).append(v.stripe_px)
    return {k: np.concatenate(v) for k, v in out.items()}


def plane_error(found: LightPlane, truth: LightPlane, at_mm: np.ndarray) -> tuple[float, float]:
    """Angle between two planes (deg) and their distance apart at a point of interest (mm)."""
    angle = angle_between_deg(found.normal, truth.normal)
    p = at_mm - ((at_mm @ truth.normal) - truth.offset_mm) * truth.normal  # on the true plane
    return angle, abs(float(found.normal @ p) - found.offset_mm)


def frame_turn(recovered: Camera, truth: Camera, step_px: int = 16, *,
               pixels: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """The rotation that best takes a recovered camera's frame onto the true camera's.

    Intrinsics that are slightly off (a principal point half a pixel away, traded against
    the tangential distortion) turn the whole camera frame a little: every ray, plane and
    axis found with them is turned alike, which changes nothing that alignment needs. The
    rotation is the Kabsch fit of the recovered rays onto the true rays of the same pixels
    over the image (or at the ``pixels`` given: where the stripes fall).

    Returns:
        ``(R_true_recovered, rms_px)``: the rotation, and the RMS ray error left after it,
        in pixels (what really differs between the two cameras).
    """
    if pixels is None:
        v, u = np.mgrid[0:truth.height:step_px, 0:truth.width:step_px]
        pixels = np.stack([u.ravel(), v.ravel()], axis=1)
    px = np.asarray(pixels, dtype=float)
    rays = [np.hstack([cam.undistort(px), np.ones((len(px), 1))]) for cam in (recovered, truth)]
    ok = np.isfinite(rays[0]).all(axis=1) & np.isfinite(rays[1]).all(axis=1)
    a, b = (r[ok] / np.linalg.norm(r[ok], axis=1, keepdims=True) for r in rays)
    uu, _, vt = np.linalg.svd(b.T @ a)
    R = uu @ np.diag([1.0, 1.0, np.linalg.det(uu @ vt)]) @ vt
    f_px = float(np.sqrt(truth.matrix[0, 0] * truth.matrix[1, 1]))
    rms = float(np.sqrt(np.mean(np.sum((a @ R.T - b) ** 2, axis=1)))) * f_px
    return R, rms


@dataclass(frozen=True)
class ArmObservation:
    """One commanded move of an arm and the beam's axis measured before and after it.

    ``delta_R``, ``delta_t``: the move in the arm's base frame (``x' = R x + t``, mm);
    axes in the camera frame as (point on the axis, unit direction).
    """

    delta_R: np.ndarray
    delta_t: np.ndarray
    before: tuple[np.ndarray, np.ndarray]
    after: tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class HandEye:
    R_cam_base: np.ndarray
    t_cam_base: np.ndarray
    rms_deg: float  # direction residuals
    rms_mm: float  # axis position residuals


def solve_hand_eye(observations: list[ArmObservation], *, R0: np.ndarray | None = None,
                   t0: np.ndarray | None = None) -> HandEye:
    """The pose of an arm's base in the camera frame from known moves of its beam.

    A move ``(R_b, t_b)`` in the base frame is ``(R R_b R^T, R t_b + t - R R_b R^T t)`` in
    the camera frame for the base pose ``(R, t)``; the beam's measured axis before the move,
    carried by it, must fall on the axis measured after. Least squares on the directions
    (radians, weighted by a 100 mm lever) and on the distances of two carried axis points
    from the measured line, from several starting rotations (or the one given).

    Raises:
        CalibrationRefused: fewer than three moves, or moves that leave the pose undetermined.
    """
    from scipy.optimize import least_squares

    if len(observations) < 3:
        raise CalibrationRefused(f"{len(observations)} move(s); three or more (rotations and translations) are needed")
    rotations = [np.linalg.norm(cv2.Rodrigues(o.delta_R)[0]) for o in observations]
    if max(rotations) < np.radians(0.5):
        raise CalibrationRefused("no move rotates the beam; the base's position cannot be found from translations alone")

    def residuals(x):
        R = cv2.Rodrigues(x[:3])[0]
        t = x[3:]
        out = []
        for o in observations:
            Rc = R @ o.delta_R @ R.T
            tc = R @ o.delta_t + t - Rc @ t
            p, d = o.before
            q, e = o.after
            d2 = Rc @ d
            out.extend(100.0 * np.cross(d2 if d2 @ e >= 0 else -d2, e))
            for s in (-80.0, 80.0):
                moved = Rc @ (p + s * d) + tc
                v = moved - q
                out.extend(v - (v @ e) * e)
        return np.array(out)

    starts = []
    if R0 is not None:
        starts.append(np.concatenate([cv2.Rodrigues(R0)[0].ravel(), t0 if t0 is not None else np.zeros(3)]))
    else:
        rng = np.random.default_rng(0)
        centre = np.mean([o.before[0] for o in observations], axis=0)
        for _ in range(24):
            v = rng.normal(size=3)
            v = v / np.linalg.norm(v) * rng.uniform(0, np.pi)
            starts.append(np.concatenate([v, centre]))
    best = min((least_squares(residuals, x0, method="lm") for x0 in starts), key=lambda r: r.cost)
    res = best.fun.reshape(len(observations), -1)
    J = best.jac
    if np.linalg.matrix_rank(J, tol=1e-6 * np.abs(J).max()) < 6:
        raise CalibrationRefused("the moves leave the base pose undetermined; rotate about two axes and translate")
    R = cv2.Rodrigues(best.x[:3])[0]
    return HandEye(R, best.x[3:], float(np.degrees(np.sqrt(np.mean((res[:, :3] / 100.0) ** 2))) ),
                   float(np.sqrt(np.mean(res[:, 3:] ** 2))))
