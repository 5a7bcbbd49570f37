"""The renderer's board: its squares integrated over each pixel's area."""

import numpy as np

from vision.calibration import Camera
from vision.render import Board, Scene, Sensor, render_radiance


def test_a_board_edge_is_integrated_over_the_pixel():
    # A fronto-parallel board 1000 mm from a pinhole camera with f = 1000 px: one pixel is
    # 1 mm on the board. The edge between the first two squares (board x = 30 mm) falls
    # 0.3 px into a pixel, so that pixel sees 0.3 of the first (black) square and 0.7 of
    # the next (white) one; its neighbours see one colour each.
    f, cx = 1000.0, 49.0
    cam = Camera(100, 60, np.array([[f, 0, cx], [0, f, 30.0], [0, 0, 1]]), np.zeros(5))
    # Pixel 49 covers camera x -0.5 ... 0.5 mm; with the board's origin at x = -30.2 mm the
    # edge (board x = 30 mm) is at camera x -0.2 mm. Point samples (two per pixel, at -0.25 and
    # +0.25 mm) would give half and half.
    x0 = -30.2
    board = Board(np.eye(3), np.array([x0, -15.0, 1000.0]), cols=3, rows=2, square_mm=30.0)
    scene = Scene(cam, (), (), ambient=1.0, sensor=Sensor(read_noise=0, shot_noise=0, supersample=2), board=board)
    rad = render_radiance(scene, lit=frozenset())
    shade = 0.5 + 0.5 * 1.0  # the board faces the camera (to 1e-6 near the optical axis)
    row = rad[30] / shade
    assert abs(row[49] - (0.3 * board.black + 0.7 * board.white)) < 2e-3, row[47:52]
    assert abs(row[48] - board.black) < 2e-3 and abs(row[50] - board.white) < 2e-3
