"""Calibration targets: circle grids found where their circles' images centre, their layout
as OpenCV counts it, the ellipse-centre model against an independent ellipse fit, and
every refusal."""

import dataclasses
import math

import cv2
import numpy as np
import pytest

from vision.calibration import Camera
from vision.render import render
from vision.rigs import board_at
from vision.calibration.targets import CalibrationRefused, Charuco, Target, ellipse_centres, read_circle_radius_mm

GRIDS = (("symmetric", 7, 5, 35.0, 10.0), ("asymmetric", 4, 9, 20.0, 5.0))


def _view(small_rig, kind, cols, rows, spacing, radius, seed):
    rng = np.random.default_rng(seed)
    b = board_at(rng, np.array([0.0, 0.0, 600.0]), cols=cols, rows=rows, square_mm=spacing, min_tilt_deg=25,
                 max_tilt_deg=45, circles=kind, circle_radius_mm=radius)
    img = render(dataclasses.replace(small_rig.scene(()), board=b, ambient=0.7), rng, lit=frozenset())
    return b, img


@pytest.mark.parametrize("kind, cols, rows, spacing, radius", GRIDS)
def test_circle_grids_are_found_where_their_images_centre(small_rig, kind, cols, rows, spacing, radius):
    target = Target(kind, cols, rows, spacing)
    for seed in (1, 2):
        b, img = _view(small_rig, kind, cols, rows, spacing, radius, seed)
        ids, px = target.find(img)
        pts = target.points()[ids]
        truth = ellipse_centres(small_rig.camera, b.R, b.t, pts, radius)
        # OpenCV may give the grid in the order of one of its symmetries (a half turn): the
        # same set of centres either way.
        err = min(np.linalg.norm(px - truth, axis=1).mean(), np.linalg.norm(px[::-1] - truth, axis=1).mean())
        assert err < 0.05, (kind, seed, err)  # a tenth of the 0.5 px pixel-map target, and of blob centres' bias
        # The layout is OpenCV's: the points found are a rigid view of ``points()``.
        ok, rvec, tvec = cv2.solvePnP(pts, px, small_rig.camera.matrix, small_rig.camera.distortion)
        proj = cv2.projectPoints(pts, rvec, tvec, small_rig.camera.matrix, small_rig.camera.distortion)[0]
        assert ok and np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - px) ** 2, axis=1))) < 0.2
        # The circles' radius read back from the view, its pose known.
        assert abs(read_circle_radius_mm(small_rig.camera, b.R, b.t, img, target) - radius) < 0.03 * radius


def test_ellipse_centres_against_a_fit_to_the_projected_circle():
    # Independent truth: project points of each circle's rim (a pinhole, no distortion, so
    # the rim's image is an exact ellipse), fit a conic to them by SVD and take its centre.
    camera = Camera(1000, 800, np.array([[900.0, 0, 500], [0, 900.0, 400], [0, 0, 1]]), np.zeros(5))
    c, s = math.cos(math.radians(50)), math.sin(math.radians(50))
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    t = np.array([-60.0, -40.0, 400.0])
    centres = np.array([[10.0, 10.0, 0], [90.0, 30.0, 0], [40.0, 80.0, 0]])
    radius = 12.0
    got = ellipse_centres(camera, R, t, centres, radius)
    phi = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    for centre, g in zip(centres, got):
        rim = centre + radius * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
        uv = camera.project(rim @ R.T + t)
        x, y = uv[:, 0], uv[:, 1]
        A = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
        a, b, cc, d, e, _ = np.linalg.svd(A)[2][-1]
        centre_fit = np.linalg.solve([[2 * a, b], [b, 2 * cc]], [-d, -e])
        assert np.linalg.norm(g - centre_fit) < 1e-4
        # ... and not the projected centre, which a tilted target's circle misses by tenths of a pixel.
        assert np.linalg.norm(camera.project((centre @ R.T + t)[None])[0] - centre_fit) > 0.05


def test_target_refusals():
    with pytest.raises(CalibrationRefused, match="target kind 'hexagons'"):
        Target("hexagons", 4, 4, 10.0)
    with pytest.raises(CalibrationRefused, match="spacing nan mm"):
        Target("symmetric", 4, 4, float("nan"))
    with pytest.raises(CalibrationRefused, match="dictionary and marker side"):
        Target("charuco", 9, 6, 30.0)
    with pytest.raises(CalibrationRefused, match="DICT_9X9"):
        Target("charuco", 9, 6, 30.0, charuco=Charuco("DICT_9X9", 20.0))
    charuco = Target("charuco", 9, 6, 30.0, charuco=Charuco("DICT_4X4_50", 18.0))
    with pytest.raises(CalibrationRefused, match="plain checkerboard or a circle grid"):
        charuco.clear_of_marks(None, np.eye(3), np.zeros(3), np.zeros((4, 4)), np.zeros((1, 2)), np.zeros(1))
    blank = np.full((200, 200), 200, np.uint8)
    assert Target("asymmetric", 4, 11, 20.0).find(blank) is None
