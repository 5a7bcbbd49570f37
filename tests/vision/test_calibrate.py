"""Calibration on rendered images with known truth, and every refusal."""

import dataclasses
import math

import cv2

import numpy as np
import pytest

from vision.calibration.calibrate import CalibrationRefused, calibrate_camera, calibrate_plane, frame_turn, plane_error
from vision.calibration.targets import Target

BOARD = Target("checkerboard", 9, 6, 30.0)
from vision.calibration import Camera
from vision.geometry import rotation_about
from vision.render import Board, render
from vision.rigs import camera_calibration_views, plane_calibration_views


@pytest.mark.slow
def test_camera_intrinsics_are_recovered(small_rig, checkerboard_views):
    views = checkerboard_views
    result = calibrate_camera(views, target=BOARD)
    K, K0 = result.camera.matrix, small_rig.camera.matrix
    assert abs(K[0, 0] / K0[0, 0] - 1) < 0.002 and abs(K[1, 1] / K0[1, 1] - 1) < 0.002  # the targets
    assert abs(K[0, 2] - K0[0, 2]) < 1 and abs(K[1, 2] - K0[1, 2]) < 1
    # The fit's standard deviations account for its errors.
    for name, (i, j) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items():
        assert 0 < result.sigma[name] < 1 and abs(K[i, j] - K0[i, j]) < 4 * result.sigma[name], name
    assert abs(result.camera.distortion[0] - (-0.12)) < 0.02
    assert result.rms_px < 0.3 and len(result.per_view_px) == len(result.views_used)


def test_camera_refusals(small_rig):
    rng = np.random.default_rng(2)
    blank = [(f"blank{k}", np.full((512, 640), 40, np.uint8)) for k in range(5)]
    with pytest.raises(CalibrationRefused, match="found in 0 view"):
        calibrate_camera(blank, target=BOARD)
    few = camera_calibration_views(small_rig, rng, 2)
    with pytest.raises(CalibrationRefused, match="2 view"):
        calibrate_camera(few, target=BOARD)
    # All boards parallel to each other: the intrinsics are not determined.
    R = rotation_about(np.array([1.0, 0, 0]), math.radians(15))
    parallel = []
    for k, dx in enumerate((-60, -20, 20, 60, 0)):
        board = Board(R, np.array([-150.0 + dx, -100.0 + dx / 2, 560.0 + 10 * k]), 9, 6, 30.0)
        scene = dataclasses.replace(small_rig.scene(()), board=board, ambient=0.7)
        parallel.append((f"p{k}", render(scene, rng, lit=frozenset())))
    with pytest.raises(CalibrationRefused, match="differ by at most"):
        calibrate_camera(parallel, target=BOARD)
    with pytest.raises(CalibrationRefused, match="different sizes"):
        calibrate_camera([few[0], ("small", np.zeros((10, 10), np.uint8))], target=BOARD)


def test_a_light_plane_is_recovered(small_rig):
    rng = np.random.default_rng(3)
    truth = small_rig.calibration.planes[1]
    views = plane_calibration_views(small_rig, 1, rng, 3)
    result = calibrate_plane(small_rig.camera, views, name="L2", beam="L", target=BOARD)
    at = np.array([truth.point[0], 0.0, 520.0])
    angle, offset = plane_error(result.plane, truth, at)
    assert angle < 0.05 and offset < 0.05  # the targets are 0.05 deg and 0.1 mm
    assert result.plane.name == "L2" and result.poses == 3


def test_the_light_sheet_s_thickness_is_measured_with_dark_views(small_rig):
    """Five poses of one plane (four at least): the sheet's thickness (the renderer's slab, its standard
    deviation across the plane) from the stripes' spread. The measurement bounds blur by
    what a stripe's spread exceeds the sheet's, two sigmas thin: that must not be thicker
    than the sheet (it would hide blur), and near it to be of use (the profile's window
    cuts the slab's soft edges, so it reads a little thin). Without dark views the opened
    background takes the stripe's wings: not measured."""
    rng = np.random.default_rng(3)
    truth = small_rig.projectors[1].sheet_sd_mm
    views = plane_calibration_views(small_rig, 1, rng, 5)
    plane = calibrate_plane(small_rig.camera, views, name="L2", beam="L", target=BOARD).plane
    assert plane.sheet_lower_mm <= truth and plane.sheet_mm >= 0.85 * truth, (plane.sheet_mm, plane.sheet_sigma_mm)
    assert 0 < plane.sheet_sigma_mm < 0.1 * truth
    lit_only = calibrate_plane(small_rig.camera, [(n, lit, None) for n, lit, _ in views], name="L2", beam="L",
                               target=BOARD).plane
    assert lit_only.sheet_mm is None and lit_only.sheet_lower_mm is None
    # Three poses: a line's scatter from one degree of freedom is no measure of it.
    assert calibrate_plane(small_rig.camera, views[:3], name="L2", beam="L", target=BOARD).plane.sheet_mm is None


def test_plane_refusals(small_rig):
    rng = np.random.default_rng(4)
    views = plane_calibration_views(small_rig, 2, rng, 3)
    no_stripe = [(n, dark, dark) for n, _, dark in views]
    with pytest.raises(CalibrationRefused, match="no stripe"):
        calibrate_plane(small_rig.camera, no_stripe, name="K1", beam="K", target=BOARD)
    with pytest.raises(CalibrationRefused, match="3 or more target poses"):
        calibrate_plane(small_rig.camera, views[:2], name="K1", beam="K", target=BOARD)
    same = [views[0]] * 3  # one target pose three times: the stripe points lie on one line
    with pytest.raises(CalibrationRefused, match="one line"):
        calibrate_plane(small_rig.camera, same, name="K1", beam="K", target=BOARD)
    blank = [(n, lit, np.full_like(dark, 30)) for n, lit, dark in views]
    with pytest.raises(CalibrationRefused, match="no 9x6 board"):
        calibrate_plane(small_rig.camera, blank, name="K1", beam="K", target=BOARD)


def test_frame_turn_of_a_shifted_principal_point_is_a_turn_about_y():
    # A narrow pinhole camera whose principal point is 2 px off sees every ray turned by
    # atan(2 / f) about the y axis (to first order in the field angle).
    f, delta = 4000.0, 2.0
    truth = Camera(640, 480, np.array([[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]]), np.zeros(5))
    shifted = Camera(640, 480, np.array([[f, 0, 320.0 + delta], [0, f, 240.0], [0, 0, 1]]), np.zeros(5))
    R, rms_px = frame_turn(shifted, truth)
    turn = math.atan(delta / f)
    expected = rotation_about(np.array([0.0, 1.0, 0.0]), turn)
    assert np.abs(R - expected).max() < 0.01 * turn
    assert rms_px < 0.01
    R_same, rms_same = frame_turn(truth, truth)
    assert np.abs(R_same - np.eye(3)).max() < 1e-12 and rms_same < 1e-9


def _drawn_board(A: np.ndarray, origin_px: np.ndarray, cols: int, rows: int, size: tuple[int, int],
                 samples: int = 16) -> np.ndarray:
    """A checkerboard drawn through the affine map ``pixel = origin + A @ (x, y)`` (x, y in
    squares), each pixel the mean of ``samples^2`` points, then slightly blurred as a lens would."""
    import cv2

    w, h = size
    o = (np.arange(samples) + 0.5) / samples - 0.5
    u = (np.arange(w)[:, None] + o).ravel()
    v = (np.arange(h)[:, None] + o).ravel()
    uu, vv = np.meshgrid(u, v)
    xy = np.linalg.solve(A, np.stack([uu.ravel() - origin_px[0], vv.ravel() - origin_px[1]]))
    cell = np.floor(xy).astype(int)
    inside = (cell[0] >= 0) & (cell[0] <= cols) & (cell[1] >= 0) & (cell[1] <= rows)
    dark = inside & ((cell[0] + cell[1]) % 2 == 0)
    img = np.where(dark, 20.0, 220.0).reshape(h, samples, w, samples).mean(axis=(1, 3))
    return cv2.GaussianBlur(img, (0, 0), 0.7).round().astype(np.uint8)


@pytest.mark.slow
def test_saddle_points_put_corners_at_the_drawn_junctions():
    # A sheared, turned board drawn with exact area sampling: its inner corners are at
    # origin + A @ (i, j); the refinement must find them far below a pixel, from a start
    # a third of a pixel off.
    from vision.calibration.targets import saddle_points

    turn = math.radians(17.0)
    A = 19.0 * np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]]) @ np.array([[1.0, 0.25], [0, 0.8]])
    origin = np.array([60.3, 20.7])
    cols, rows = 5, 4
    img = _drawn_board(A, origin, cols, rows, (200, 160))
    j, i = np.mgrid[1:rows + 1, 1:cols + 1]
    truth = origin + np.stack([i.ravel(), j.ravel()], axis=1) @ A.T
    start = truth + np.random.default_rng(3).uniform(-0.33, 0.33, truth.shape)
    found = saddle_points(img, start)
    err = np.linalg.norm(found - truth, axis=1)
    assert err.max() < 0.04 and err.mean() < 0.02, err


def test_plane_points_are_kept_only_clear_of_black_squares():
    # Board frame, 30 mm squares, the square at the origin black (parity 0) or white (1).
    from vision.calibration.targets import _on_white

    xy = np.array([[45.0, 15.0],    # middle of the white square (1, 0)
                   [31.0, 15.0],    # on white, 1 mm from the black square (0, 0)
                   [15.0, 15.0],    # on the black square (0, 0)
                   [-10.0, 15.0],   # in the white margin, 10 mm from the checker area
                   [-1.0, 15.0]])   # in the margin, 1 mm from black
    margin = np.full(len(xy), 3.0)
    assert _on_white(xy, margin, 0, 9, 6, 30.0).tolist() == [True, False, False, True, False]
    assert _on_white(xy, margin, 1, 9, 6, 30.0).tolist() == [False, False, True, True, True]


@pytest.mark.slow
def test_charuco_views_partly_out_of_the_image_calibrate_the_camera(small_rig, charuco_views):
    # A ChArUco board counts where a checkerboard would not: every third view is centred
    # near the image's edge, part of it out of view; views the plain detector cannot use
    # give the ChArUco detector their visible corners, and the calibration meets the
    # issue's targets.
    from tests.conftest import CHARUCO
    from vision.calibration.targets import board_points, find_board, find_charuco
    from vision.rigs import board_at, charuco_texture

    charuco = CHARUCO
    board = charuco.board(9, 6, 30.0)
    texture = charuco_texture(board)
    views = charuco_views
    partial = 0  # views only the ChArUco detector can use
    for _, img in views:
        if find_board(img, 9, 6) is None:
            partial += find_charuco(img, board) is not None
    assert partial >= 3
    result = calibrate_camera(views, target=Target("charuco", 9, 6, 30.0, charuco=charuco))
    K, K0 = result.camera.matrix, small_rig.camera.matrix
    assert abs(K[0, 0] / K0[0, 0] - 1) < 0.002 and abs(K[1, 1] / K0[1, 1] - 1) < 0.002
    assert abs(K[0, 2] - K0[0, 2]) < 1 and abs(K[1, 2] - K0[1, 2]) < 1
    # The corners found are where the board's corners project.
    b = board_at(np.random.default_rng(9), np.array([0.0, 0.0, 600.0]), min_tilt_deg=20, max_tilt_deg=30,
                 texture=texture)
    img = render(dataclasses.replace(small_rig.scene(()), board=b, ambient=0.7), np.random.default_rng(1),
                 lit=frozenset())
    ids, corners = find_charuco(img, board)
    truth = small_rig.camera.project(board_points(9, 6, 30.0)[ids].astype(float) @ b.R.T + b.t)
    assert len(ids) >= 30 and np.linalg.norm(corners - truth, axis=1).mean() < 0.1


def test_charuco_refusals():
    from vision.calibration.targets import Charuco

    with pytest.raises(CalibrationRefused, match="DICT_9X9"):
        Charuco("DICT_9X9", 20.0).board(9, 6, 30.0)
    with pytest.raises(CalibrationRefused, match="less than the square"):
        Charuco("DICT_4X4_50", 30.0).board(9, 6, 30.0)
    blank = [(f"blank{k}", np.full((512, 640), 40, np.uint8)) for k in range(5)]
    with pytest.raises(CalibrationRefused, match="ChArUco board was found in 0 view"):
        calibrate_camera(blank, target=Target("charuco", 9, 6, 30.0, charuco=Charuco("DICT_4X4_50", 18.0)))


@pytest.mark.slow
@pytest.mark.parametrize("kind, with_dark, colour", [
    ("checkerboard", False, False),   # no dark view: the stripe's line painted out to find the target
    ("asymmetric", True, False),      # a circle grid
    ("checkerboard", True, True),     # a red laser on a colour camera, stored as JPEG, read on its red channel
])
def test_a_light_plane_from_other_targets_and_views(small_rig, kind, with_dark, colour):
    from vision.calibration.calibrate import plane_view
    from vision.images import decode_image

    rng = np.random.default_rng(11)
    truth = small_rig.calibration.planes[1]
    circles = kind == "asymmetric"
    board = dict(cols=4, rows=11, square_mm=20.0, circles="asymmetric", circle_radius_mm=5.0) if circles else {}
    target = Target(kind, 4, 11, 20.0) if circles else BOARD
    views = plane_calibration_views(small_rig, 1, rng, 4, **board)
    if colour:
        def red(lit, dark):
            data = cv2.imencode(".jpg", np.dstack([dark, dark, lit]), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
            return decode_image(data, "v.jpg", channel="red")
        views = [(n, red(lit, dark), red(dark, dark)) for n, lit, dark in views]
    if not with_dark:
        views = [(n, lit, None) for n, lit, _ in views]
    result = calibrate_plane(small_rig.camera, views, name="L2", beam="L", target=target)
    at = np.array([truth.point[0], 0.0, 520.0])
    angle, offset = plane_error(result.plane, truth, at)
    assert result.poses == 4 and angle < 0.05 and offset < 0.15  # the plane targets, with the true camera
    if not with_dark:
        # The target points under the stripe's line are left out of the pose: none of those
        # used lies within the clearance of the line through the stripe's points.
        from vision.calibration.calibrate import LIT_ONLY_CLEAR_PX

        dark_views = plane_calibration_views(small_rig, 1, np.random.default_rng(11), 4)
        for (n, lit, _), (_, _, dark) in zip(views, dark_views):
            lit_only, with_dark_view = (plane_view(small_rig.camera, target, n, "L2", lit, d) for d in (None, dark))
            assert len(lit_only.ids) < len(with_dark_view.ids)
            p0, d = lit_only.stripe_px.mean(axis=0), np.linalg.svd(lit_only.stripe_px - lit_only.stripe_px.mean(axis=0))[2][0]
            across = np.abs((lit_only.points_px - p0) @ np.array([-d[1], d[0]]))
            assert across.min() > LIT_ONLY_CLEAR_PX


def test_planes_and_camera_file_refusals(small_rig):
    from vision.calibration.calibrate import calibrate_planes, camera_prior

    cam = small_rig.camera
    with pytest.raises(CalibrationRefused, match="no light plane given"):
        calibrate_planes(cam, [], target=BOARD)
    with pytest.raises(CalibrationRefused, match="plane 'L1' is given more than once"):
        calibrate_planes(cam, [("L1", "L", []), ("L1", "L", [])], target=BOARD)
    assert camera_prior({"camera": {}}, cam) is None  # an older camera file: no prior
    good = {"distortion": "k1 k2 p1 p2", "covariance": np.diag([0.01] * 4 + [1e-6] * 4).tolist()}
    mean, cov, model = camera_prior({"quality": good}, cam)
    assert model == "k1 k2 p1 p2" and mean[0] == cam.matrix[0, 0] and cov.shape == (8, 8)
    with pytest.raises(CalibrationRefused, match="'quality.distortion'"):
        camera_prior({"quality": {**good, "distortion": "k9"}}, cam)
    for bad in (np.eye(3).tolist(), [[float("nan")] * 8] * 8, (-np.eye(8)).tolist(), "diagonal"):
        with pytest.raises(CalibrationRefused, match="'quality.covariance'.*8x8"):
            camera_prior({"quality": {**good, "covariance": bad}}, cam)
