"""Calibration targets: how each is laid out, found in an image, and where on it a
light stripe can be measured.

Four kinds: a checkerboard (its inner corners, refined as saddle points), a ChArUco board
(corners known by their markers, so part of the board is enough), and symmetric or
asymmetric circle grids (the usual target of light-stripe sensors: dark circles on white,
their centres found by OpenCV's ``findCirclesGrid`` and refined as the centroid of each
circle's darkness). A circle's image is an ellipse whose centre is not quite the projection
of the circle's centre (Heikkila 2000); ``ellipse_centres`` gives where it really is, and
the joint refinement (``vision.calibration.refine``) fits that.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision.calibration import Camera


class CalibrationRefused(ValueError):
    """Images that cannot give a trustworthy calibration; the message says why."""


KINDS = ("checkerboard", "charuco", "symmetric", "asymmetric")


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




@dataclass(frozen=True)
class Target:
    """A flat calibration target.

    Attributes:
        kind: ``checkerboard``, ``charuco`` (``charuco`` gives its markers), ``symmetric``
            or ``asymmetric`` (circle grids).
        cols, rows: As OpenCV counts them: inner corners of a checkerboard; circles per
            row and rows of a circle grid (an asymmetric grid's rows are offset by half the
            spacing in turn: ``cols`` circles in each row, ``rows`` rows).
        spacing_mm: A checkerboard's square; a symmetric grid's centre spacing; an asymmetric
            grid's spacing between rows (centres in a row are twice that apart), so that
            centre ``(i, j)`` (row, column) is at ``((2 j + i mod 2) s, i s)``, OpenCV's convention.
    """

    kind: str
    cols: int
    rows: int
    spacing_mm: float
    charuco: Charuco | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise CalibrationRefused(f"target kind {self.kind!r}: expected one of {', '.join(KINDS)}")
        if not (np.isfinite(self.spacing_mm) and self.spacing_mm > 0):
            raise CalibrationRefused(f"target spacing {self.spacing_mm} mm: expected a positive number")
        if (self.kind == "charuco") != (self.charuco is not None):
            raise CalibrationRefused("a ChArUco target needs its dictionary and marker side, and only it")
        if self.charuco is not None:
            self.charuco.board(self.cols, self.rows, self.spacing_mm)  # refuses a bad dictionary or marker

    @property
    def circles(self) -> bool:
        return self.kind in ("symmetric", "asymmetric")

    def describe(self) -> str:
        names = {"checkerboard": "board", "charuco": "ChArUco board", "symmetric": "symmetric circle grid",
                 "asymmetric": "asymmetric circle grid"}
        return f"{self.cols}x{self.rows} {names[self.kind]}"

    def points(self) -> np.ndarray:
        """(N, 3) the target's points in its own frame (mm, z = 0), in the order ``find`` gives them."""
        s = self.spacing_mm
        if self.kind == "asymmetric":
            i, j = np.mgrid[0:self.rows, 0:self.cols]
            xy = np.stack([(2 * j + i % 2).ravel() * s, i.ravel() * s], axis=1)
            return np.column_stack([xy + s, np.zeros(len(xy))])
        return board_points(self.cols, self.rows, s).astype(np.float64)

    def size_mm(self) -> tuple[float, float]:
        """The target area's width and height (the points lie inside, one spacing from its edges)."""
        s = self.spacing_mm
        if self.kind == "asymmetric":
            return (2 * self.cols + 1) * s, (self.rows + 1) * s
        return (self.cols + 1) * s, (self.rows + 1) * s

    def find(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The target's points seen in a view: (indices into ``points()`` (M,), sub-pixel
        image points (M, 2)), or None when the target is not found."""
        if self.kind == "checkerboard":
            corners = find_board(image, self.cols, self.rows)
            return None if corners is None else (np.arange(len(corners)), corners)
        if self.kind == "charuco":
            return find_charuco(image, self.charuco.board(self.cols, self.rows, self.spacing_mm))
        centres = find_circles(image, self.cols, self.rows, asymmetric=self.kind == "asymmetric")
        return None if centres is None else (np.arange(len(centres)), centres)

    def clear_of_marks(self, camera: Camera, R: np.ndarray, t_mm: np.ndarray, image: np.ndarray,
                       xy_mm: np.ndarray, margin_mm: np.ndarray) -> np.ndarray:
        """Which points of the target (its frame, mm) are on white, with no mark (black
        square or circle) within their margin: where a stripe's profile is the stripe's.

        Raises:
            CalibrationRefused: a ChArUco target (its white squares hold markers).
        """
        if self.kind == "charuco":
            raise CalibrationRefused("the light planes are calibrated on a plain checkerboard or a circle grid "
                                     "(a ChArUco board's white squares hold markers)")
        if self.kind == "checkerboard":
            parity = _black_parity(camera, R, t_mm, image, self.cols, self.rows, self.spacing_mm)
            return _on_white(xy_mm, margin_mm, parity, self.cols, self.rows, self.spacing_mm)
        radius_mm = read_circle_radius_mm(camera, R, t_mm, image, self)
        centres = self.points()[:, :2]
        d = np.linalg.norm(xy_mm[:, None, :] - centres[None], axis=2).min(axis=1)
        return d > radius_mm + margin_mm


def find_circles(image: np.ndarray, cols: int, rows: int, *, asymmetric: bool) -> np.ndarray | None:
    """Sub-pixel centres of a grid of dark circles, (rows * cols, 2) in OpenCV's order, or None.

    ``findCirclesGrid`` finds the grid from blobs (thresholded, so centres off by a tenth of
    a pixel; a dim view stretched to full scale first); each centre is then the centroid of its circle's darkness (the white level
    minus the image, in a window that holds the circle and white around it), twice, which
    is the centre of the circle's image, as blurred and sampled.
    """
    params = cv2.SimpleBlobDetector_Params()
    params.minArea, params.maxArea = 12.0, float(image.shape[0] * image.shape[1]) / 8
    params.minDistBetweenBlobs = 4.0
    detector = cv2.SimpleBlobDetector_create(params)
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if asymmetric else cv2.CALIB_CB_SYMMETRIC_GRID
    # The blob detector thresholds at fixed grey levels: a dim view is stretched to full scale first.
    top = max(1.0, float(np.percentile(image, 99.5)))
    stretched = np.clip(image.astype(np.float32) * (255.0 / top), 0, 255).astype(np.uint8)
    found, centres = cv2.findCirclesGrid(stretched, (cols, rows), flags=flags, blobDetector=detector)
    if not found:
        return None
    return circle_centroids(image, centres.reshape(-1, 2).astype(np.float64))


def circle_centroids(image: np.ndarray, centres_px: np.ndarray, *, iterations: int = 3) -> np.ndarray:
    """Each dark circle's centre as the centroid of its darkness about a start near it.

    The window is half the distance to the nearest other centre (it holds one circle and
    white around it); the white level is the window's 90th percentile, the darkness below
    a tenth of the contrast is left out (noise in the white)."""
    img = image.astype(np.float64)
    h, w = img.shape[:2]
    apart = np.linalg.norm(centres_px[:, None] - centres_px[None], axis=2)
    np.fill_diagonal(apart, np.inf)
    out = centres_px.copy()
    for k, c in enumerate(centres_px):
        r = max(3.0, 0.5 * float(apart[k].min()))
        for _ in range(iterations):
            x0, x1 = int(max(0, np.floor(out[k, 0] - r))), int(min(w, np.ceil(out[k, 0] + r) + 1))
            y0, y1 = int(max(0, np.floor(out[k, 1] - r))), int(min(h, np.ceil(out[k, 1] + r) + 1))
            yy, xx = np.mgrid[y0:y1, x0:x1]
            inside = (xx - out[k, 0]) ** 2 + (yy - out[k, 1]) ** 2 <= r * r
            vals = img[y0:y1, x0:x1][inside]
            white, black = np.percentile(vals, 90), vals.min()
            dark = np.clip(white - vals - 0.1 * (white - black), 0, None)
            if dark.sum() <= 0:
                break
            out[k] = [np.sum(dark * xx[inside]) / dark.sum(), np.sum(dark * yy[inside]) / dark.sum()]
    return out


def ellipse_centres(camera: Camera, R: np.ndarray, t_mm: np.ndarray, centres_mm: np.ndarray,
                    radius_mm: float) -> np.ndarray:
    """Where the images of circles of a target centre, (N, 2) px.

    A circle's image is an ellipse whose centre is the pole of the line at infinity under
    the image conic ``H^-T C H^-1`` (``H = [r1 r2 t]`` on normalised coordinates), off the
    projected centre by up to a tenth of a pixel on a tilted target; the lens distortion
    then moves it as it moves the point itself (to first order over the ellipse)."""
    H = np.column_stack([R[:, 0], R[:, 1], t_mm])
    Hinv = np.linalg.inv(H)
    out = np.empty((len(centres_mm), 3))
    for k, (cx, cy) in enumerate(centres_mm[:, :2]):
        C = np.array([[1.0, 0, -cx], [0, 1.0, -cy], [-cx, -cy, cx * cx + cy * cy - radius_mm ** 2]])
        A = Hinv.T @ C @ Hinv
        out[k] = np.linalg.solve(A, [0.0, 0.0, 1.0])
    xy = out[:, :2] / out[:, 2:3]
    return camera.project(np.column_stack([xy, np.ones(len(xy))]))


def read_circle_radius_mm(camera: Camera, R: np.ndarray, t_mm: np.ndarray, image: np.ndarray, target: Target) -> float:
    """The circles' radius on the target, from their area in a view whose pose is known:
    each circle's dark area (pixels darker than halfway between its window's white and
    black), carried onto the target by the local scale of the projection; the median."""
    s = target.spacing_mm
    centres = target.points()
    p = centres @ R.T + t_mm
    uv = camera.project(p)
    du = camera.project((centres + [1.0, 0, 0]) @ R.T + t_mm) - uv
    dv = camera.project((centres + [0, 1.0, 0]) @ R.T + t_mm) - uv
    px_per_mm2 = np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0])
    reach = 0.5 * s * np.sqrt(px_per_mm2)  # half the spacing, in pixels
    img = image.astype(np.float64)
    h, w = img.shape[:2]
    radii = []
    for (u, v), r, scale in zip(uv, reach, px_per_mm2):
        x0, x1, y0, y1 = int(u - r), int(u + r) + 1, int(v - r), int(v + r) + 1
        if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
            continue
        win = img[y0:y1, x0:x1]
        yy, xx = np.mgrid[y0:y1, x0:x1]
        inside = (xx - u) ** 2 + (yy - v) ** 2 <= r * r
        vals = win[inside]
        white, black = np.percentile(vals, 90), vals.min()
        dark = np.clip((white - vals) / max(white - black, 1e-9), 0, 1)
        radii.append(np.sqrt(dark.sum() / scale / np.pi))
    if not radii:
        raise CalibrationRefused("the circles' size cannot be read: no circle wholly in view")
    return float(np.median(radii))


