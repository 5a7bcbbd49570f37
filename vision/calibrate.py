"""Calibration from images: the camera (checkerboard, OpenCV/Zhang, 5 distortion
coefficients) and each light plane (its stripe on a flat target whose pose the same
checkerboard gives, at three or more poses; RANSAC then SVD), as the 1984 CMU sensor and
the Ciclop/Horus scanner do."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision.calibration import Camera, LightPlane
from vision.geometry import angle_between_deg, unit
from vision.stripes import detect_stripes


class CalibrationRefused(ValueError):
    """Images that cannot give a trustworthy calibration; the message says why."""


_SUBPIX = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)


def board_points(cols: int, rows: int, square_mm: float) -> np.ndarray:
    """(rows * cols, 3) inner corners in the board frame, row by row (OpenCV's order)."""
    j, i = np.mgrid[1:rows + 1, 1:cols + 1]
    return np.stack([i.ravel() * square_mm, j.ravel() * square_mm, np.zeros(i.size)], axis=1).astype(np.float32)


@dataclass(frozen=True)
class Charuco:
    """A ChArUco board: the checkerboard with an ArUco marker in each white square, so that
    each corner is known by the markers beside it and a partly visible board still counts.

    Attributes:
        dictionary: OpenCV's name of the marker dictionary, e.g. ``"DICT_4X4_50"``.
        marker_mm: Side of a marker (smaller than the square).
    """

    dictionary: str
    marker_mm: float

    def board(self, cols: int, rows: int, square_mm: float):
        """OpenCV's board of ``(cols + 1) x (rows + 1)`` squares (``cols x rows`` inner corners)."""
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise CalibrationRefused(f"ChArUco dictionary {self.dictionary!r} is not one of OpenCV's "
                                     "(e.g. DICT_4X4_50, DICT_5X5_100)")
        if not 0 < self.marker_mm < square_mm:
            raise CalibrationRefused(f"ChArUco marker side {self.marker_mm} mm: expected more than 0 and "
                                     f"less than the square's {square_mm} mm")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((cols + 1, rows + 1), square_mm, self.marker_mm, d)


MIN_CHARUCO_CORNERS = 8


def find_charuco(image: np.ndarray, board) -> tuple[np.ndarray, np.ndarray] | None:
    """The ChArUco corners seen in a view: (ids (N,), sub-pixel corners (N, 2)), or None when
    fewer than ``MIN_CHARUCO_CORNERS`` are found."""
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(image)
    if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
        return None
    # Only the strip between a corner and the markers beside it holds the corner alone.
    clear = (board.getSquareLength() - board.getMarkerLength()) / 2 / board.getSquareLength()
    return ids.ravel(), saddle_points(image, corners.reshape(-1, 2).astype(np.float64), clear_fraction=0.8 * clear)


def find_board(image: np.ndarray, cols: int, rows: int) -> np.ndarray | None:
    """Sub-pixel inner corners of a checkerboard, (rows * cols, 2), or None."""
    found, corners = cv2.findChessboardCorners(image, (cols, rows),
                                               cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    corners = cv2.cornerSubPix(image, corners, (5, 5), (-1, -1), _SUBPIX).reshape(-1, 2)
    return saddle_points(image, corners.astype(np.float64))


def _saddle_fit(radius_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Window offsets and the weighted least-squares solver of the quadric
    ``a dx^2 + b dx dy + c dy^2 + d dx + e dy + f`` over a (2r+1)^2 window."""
    dy, dx = (o.ravel() for o in np.mgrid[-radius_px:radius_px + 1, -radius_px:radius_px + 1])
    A = np.stack([dx * dx, dx * dy, dy * dy, dx, dy, np.ones(dx.size)], axis=1).astype(np.float64)
    w = np.exp(-(dx * dx + dy * dy) / (2 * (radius_px / 1.5) ** 2))
    solver = np.linalg.pinv(A * w[:, None]) * w[None, :]
    return dx, dy, solver


def saddle_points(image: np.ndarray, corners_px: np.ndarray, *, iterations: int = 4,
                  clear_fraction: float = 0.25) -> np.ndarray:
    """Checkerboard corners refined as the saddle points of the smoothed image.

    A blurred X-junction is a saddle of the intensity surface; a quadric fitted to a small
    window around each corner of the smoothed image puts it at the saddle point (Lucchese and
    Mitra, 2002). Measured on the station's rendered boards it halves cornerSubPix's mean
    error (0.051 to 0.022 px without noise, 0.057 to 0.030 px with it). The window is a quarter of the
    board's squares (at most 4 px) so that only the four edges meeting at the corner fall in
    it. A corner whose fit is no saddle, or moves it more than a pixel, keeps its input.

    Args:
        image: The board image, 8-bit or 16-bit single channel.
        corners_px: (N, 2) corners from cornerSubPix, of one board (their spacing sizes the window).
        clear_fraction: Fraction of the square's side around a corner that holds nothing but
            the four squares' edges (a quarter for a checkerboard; less beside ChArUco markers).

    Returns:
        (N, 2) refined corners, float64.
    """
    spacing_px = 16.0
    if len(corners_px) > 1:
        apart = np.linalg.norm(corners_px[:, None] - corners_px[None], axis=2)
        np.fill_diagonal(apart, np.inf)
        spacing_px = float(np.median(apart.min(axis=1)))
    r = int(np.clip(spacing_px * clear_fraction, 2, 4))
    smooth = cv2.GaussianBlur(image.astype(np.float32), (0, 0), r / 2.7)
    dx, dy, solver = _saddle_fit(r)
    h, w = smooth.shape
    out = corners_px.copy()
    centre = np.rint(corners_px).astype(int)
    inside = (centre[:, 0] >= r) & (centre[:, 0] < w - r) & (centre[:, 1] >= r) & (centre[:, 1] < h - r)
    for _ in range(iterations):
        c = centre[inside]
        coef = smooth[c[:, 1, None] + dy, c[:, 0, None] + dx] @ solver.T
        a, b, cc, d, e = coef[:, 0], coef[:, 1], coef[:, 2], coef[:, 3], coef[:, 4]
        det = 4 * a * cc - b * b
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = (b * e - 2 * cc * d) / det
            sy = (b * d - 2 * a * e) / det
        new = c + np.stack([sx, sy], axis=1)
        ok = (det < 0) & (np.linalg.norm(new - corners_px[inside], axis=1) < 1.0)
        idx = np.nonzero(inside)[0]
        out[idx[ok]] = new[ok]
        out[idx[~ok]] = corners_px[idx[~ok]]
        moved = np.rint(out).astype(int)
        inside &= (moved[:, 0] >= r) & (moved[:, 0] < w - r) & (moved[:, 1] >= r) & (moved[:, 1] < h - r)
        centre = np.where(inside[:, None], moved, centre)
    return out


SIGMA_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class CameraCalibration:
    camera: Camera
    rms_px: float
    per_view_px: list[float]
    views_used: list[str]
    views_without_board: list[str]
    suspects: list[str]  # views whose error spoils the fit (more than 3x the median)
    sigma: dict[str, float]  # standard deviations of fx fy cx cy (px) and k1 k2 p1 p2 k3, from the fit


def calibrate_camera(images: list[tuple[str, np.ndarray]], *, cols: int, rows: int, square_mm: float,
                     drop: tuple[str, ...] = (), min_views: int = 4,
                     charuco: Charuco | None = None) -> CameraCalibration:
    """OpenCV (Zhang) calibration with ``k1, k2, p1, p2, k3``.

    Args:
        images: ``(name, grey image)`` views of the board at varied poses.
        drop: Names of views to leave out (e.g. suspects of an earlier run).
        charuco: The board is a ChArUco board: views that show part of it count (at least
            ``MIN_CHARUCO_CORNERS`` corners); otherwise a plain checkerboard, all of it in view.

    Raises:
        CalibrationRefused: too few views with the board, mixed image sizes, or poses that
            do not constrain the intrinsics (all boards nearly parallel).
    """
    if not images:
        raise CalibrationRefused("no images given")
    shapes = {img.shape for _, img in images}
    if len(shapes) > 1:
        raise CalibrationRefused(f"the images have different sizes: {sorted(shapes)}")
    obj = board_points(cols, rows, square_mm)
    charuco_board = None if charuco is None else charuco.board(cols, rows, square_mm)
    used, found_pts, found_obj, missing = [], [], [], []
    for name, img in images:
        if name in drop:
            continue
        if charuco_board is None:
            corners, seen = find_board(img, cols, rows), slice(None)
        else:
            found = find_charuco(img, charuco_board)
            corners, seen = (None, None) if found is None else (found[1], found[0])
        if corners is None:
            missing.append(name)
        else:
            used.append(name)
            found_pts.append(corners.astype(np.float32))
            found_obj.append(obj[seen])
    kind = f"{cols}x{rows} {'ChArUco ' if charuco else ''}board"
    if len(used) < min_views:
        raise CalibrationRefused(
            f"the {kind} was found in {len(used)} view(s), {min_views} or more are needed"
            + (f"; not found in: {', '.join(missing)}" if missing else ""))
    h, w = images[0][1].shape[:2]
    # Degenerate views (boards all parallel) are judged under a nominal pinhole camera, not
    # the fit they would spoil: its solution, undetermined, can show any tilts.
    nominal = np.array([[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1.0]])
    normals = [cv2.Rodrigues(cv2.solvePnP(o, c, nominal, None)[1])[0][:, 2] for o, c in zip(found_obj, found_pts)]
    spread = max(angle_between_deg(a, b) for a in normals for b in normals)
    if spread < 10.0:
        raise CalibrationRefused(
            f"the board's poses differ by at most {spread:.1f} deg; tilt it (by 20 deg or more) between views")
    rms, K, dist, rvecs, tvecs, std, _, _ = cv2.calibrateCameraExtended(found_obj, found_pts, (w, h), None, None)
    sigma = dict(zip(SIGMA_NAMES, std.ravel()[:len(SIGMA_NAMES)].astype(float).tolist()))
    per_view = []
    for o, c, r, t in zip(found_obj, found_pts, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - c) ** 2, axis=1)))))
    med = float(np.median(per_view))
    suspects = [n for n, e in zip(used, per_view) if e > 3 * max(med, 0.05)]
    camera = Camera(w, h, K, dist.ravel()[:5].astype(float))
    return CameraCalibration(camera, float(rms), per_view, used, missing, suspects, sigma)


@dataclass(frozen=True)
class PlaneCalibration:
    plane: LightPlane
    rms_mm: float
    inliers: int
    points: int
    poses: int


def _board_plane(camera: Camera, image: np.ndarray, cols: int, rows: int, square_mm: float):
    corners = find_board(image, cols, rows)
    if corners is None:
        return None
    ok, rvec, tvec = cv2.solvePnP(board_points(cols, rows, square_mm), corners, camera.matrix, camera.distortion,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def _onto_board(camera: Camera, R: np.ndarray, t_mm: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """Image points back-projected onto the board: (N, 3) in the board frame, mm (z = 0)."""
    rays = np.column_stack([camera.undistort(uv_px), np.ones(len(uv_px))])
    n = R[:, 2]
    return (rays * ((n @ t_mm) / (rays @ n))[:, None] - t_mm) @ R


def _black_parity(camera: Camera, R: np.ndarray, t_mm: np.ndarray, image: np.ndarray,
                  cols: int, rows: int, square_mm: float) -> int:
    """Which squares of the board are black: 0 when the square at the board frame's origin
    is, and those with an even sum of indices; 1 otherwise (boards differ)."""
    j, i = np.mgrid[0:rows + 1, 0:cols + 1]
    centres = np.stack([(i.ravel() + 0.5) * square_mm, (j.ravel() + 0.5) * square_mm, np.zeros(i.size)], axis=1)
    uv = np.rint(camera.project(centres @ R.T + t_mm)).astype(int)
    h, w = image.shape[:2]
    seen = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    grey = image[uv[seen, 1], uv[seen, 0]].astype(float)
    even = ((i.ravel() + j.ravel()) % 2 == 0)[seen]
    return 0 if grey[even].mean() < grey[~even].mean() else 1


def _on_white(xy_mm: np.ndarray, margin_mm: np.ndarray, parity: int, cols: int, rows: int,
              square_mm: float) -> np.ndarray:
    """Points of the board (board frame, mm) with no black square within their margin."""
    a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.concatenate([[[0.0, 0.0]], np.stack([np.cos(a), np.sin(a)], axis=1)])
    cell = np.floor((xy_mm[:, None, :] + margin_mm[:, None, None] * ring[None]) / square_mm).astype(int)
    inside = (cell[..., 0] >= 0) & (cell[..., 0] <= cols) & (cell[..., 1] >= 0) & (cell[..., 1] <= rows)
    black = inside & ((cell[..., 0] + cell[..., 1]) % 2 == parity)
    return ~black.any(axis=1)


def calibrate_plane(camera: Camera, views: list[tuple[str, np.ndarray, np.ndarray]], *, name: str,
                    beam: str, cols: int, rows: int, square_mm: float, min_poses: int = 3,
                    ransac_mm: float = 0.5, seed: int = 0) -> PlaneCalibration:
    """One light plane from its stripe on the board at several poses.

    Each view is ``(name, lit image, dark image)``: the board with only this projector on,
    and with it off (the board's pose comes from the dark image, the stripe from their
    difference). The stripe's sub-pixel centre points are back-projected onto the board's
    plane; a plane is fitted to all of them by RANSAC, then refined by SVD on the inliers.

    Raises:
        CalibrationRefused: fewer than ``min_poses`` usable views (board or stripe missing),
            or poses that leave the plane undetermined (all stripe points on one line).
    """
    pts_all, problems = [], []
    for view_name, lit, dark in views:
        board = _board_plane(camera, dark, cols, rows, square_mm)
        if board is None:
            problems.append(f"{view_name}: no {cols}x{rows} board")
            continue
        stripes = detect_stripes(lit, dark)
        if not stripes:
            problems.append(f"{view_name}: no stripe")
            continue
        R, t0 = board
        centre = np.concatenate([s.centre_px for s in stripes])
        # The stripe's full width at half its peak, either side of each centre point.
        half = np.concatenate([s.normal_px * (s.width_px / 2) for s in stripes])
        on_board = [_onto_board(camera, R, t0, c) for c in (centre, centre - half, centre + half)]
        margin_mm = np.linalg.norm(on_board[2] - on_board[1], axis=1)
        parity = _black_parity(camera, R, t0, dark, cols, rows, square_mm)
        keep = _on_white(on_board[0][:, :2], margin_mm, parity, cols, rows, square_mm)
        pts_all.append(on_board[0][keep] @ R.T + t0)
    if len(pts_all) < min_poses:
        raise CalibrationRefused(
            f"plane {name}: {len(pts_all)} usable view(s), {min_poses} or more target poses are needed"
            + (f" ({'; '.join(problems)})" if problems else ""))
    pts = np.concatenate(pts_all)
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
    return PlaneCalibration(LightPlane(name, beam, normal, mean), rms, int(best.sum()), len(pts), len(pts_all))


def plane_error(found: LightPlane, truth: LightPlane, at_mm: np.ndarray) -> tuple[float, float]:
    """Angle between two planes (deg) and their distance apart at a point of interest (mm)."""
    angle = angle_between_deg(found.normal, truth.normal)
    p = at_mm - ((at_mm @ truth.normal) - truth.offset_mm) * truth.normal  # on the true plane
    return angle, abs(float(found.normal @ p) - found.offset_mm)


def frame_turn(recovered: Camera, truth: Camera, step_px: int = 16) -> tuple[np.ndarray, float]:
    """The rotation that best takes a recovered camera's frame onto the true camera's.

    Intrinsics that are slightly off (a principal point half a pixel away, traded against
    the tangential distortion) turn the whole camera frame a little: every ray, plane and
    axis found with them is turned alike, which changes nothing that alignment needs. The
    rotation is the Kabsch fit of the recovered rays onto the true rays of the same pixels
    over the image.

    Returns:
        ``(R_true_recovered, rms_px)``: the rotation, and the RMS ray error left after it,
        in pixels (what really differs between the two cameras).
    """
    v, u = np.mgrid[0:truth.height:step_px, 0:truth.width:step_px]
    px = np.stack([u.ravel(), v.ravel()], axis=1).astype(float)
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
