"""The renderer against its own models: a board's squares integrated over each pixel's
area; a beam's texture and dirt; where a glint falls."""

import math
from dataclasses import replace

import numpy as np

from vision.calibration import Camera
from vision.geometry import perpendicular_basis, unit
from vision.render import Beam, Board, Lamp, Scene, Surface, render_radiance, surface_albedo
from vision.sensor import Sensor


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


# ----- surfaces: texture, dirt, glints -------------------------------------------------

def _surface_points(beam: Beam, n: int, rng: np.random.Generator) -> np.ndarray:
    e1, e2 = perpendicular_basis(beam.direction)
    phi = rng.uniform(0, 2 * math.pi, n)
    s = rng.uniform(-0.45, 0.45, n) * beam.length_mm
    return (beam.centre_mm + np.outer(s, beam.direction)
            + beam.radius_mm * (np.outer(np.cos(phi), e1) + np.outer(np.sin(phi), e2)))


def test_texture_and_dirt_have_the_statistics_asked_for():
    rng = np.random.default_rng(0)
    plain = Beam("L", np.array([0.0, 0, 500]), np.array([1.0, 0, 0]), 25.0, 400.0, albedo=0.6)
    pts = _surface_points(plain, 20000, rng)
    assert np.allclose(surface_albedo(plain, pts), 0.6)
    textured = replace(plain, surface=Surface(texture=0.3, texture_mm=3.0, seed=5))
    a = surface_albedo(textured, pts)
    # Unit-variance field, interpolated between its cells (which lowers the variance of a
    # bilinear sample by at most half): the relative spread between 0.3 / sqrt(2) and 0.3.
    assert abs(a.mean() / 0.6 - 1) < 0.02 and 0.3 / math.sqrt(2) - 0.02 < a.std() / a.mean() < 0.3 + 0.02
    # Its features are about 3 mm: neighbours 0.5 mm apart agree, points 30 mm apart do not.
    near = surface_albedo(textured, pts + np.array([0.5, 0, 0]))
    far = surface_albedo(textured, pts + np.array([30.0, 0, 0]))
    assert np.corrcoef(a, near)[0, 1] > 0.8 and abs(np.corrcoef(a, far)[0, 1]) < 0.1
    dirty = replace(plain, surface=Surface(dirt=0.12, dirt_mm=6.0, dirt_albedo=0.1, seed=5))
    d = surface_albedo(dirty, pts)
    assert abs(np.mean(d < 0.35) - 0.12) < 0.04  # blotches (soft-edged) on about 12 % of it


def test_a_glint_lies_where_the_surface_mirrors_the_lamp_into_the_camera(small_rig):
    beam = Beam("L", np.array([0.0, 0, 520]), np.array([1.0, 0, 0]), 25.0, 300.0, albedo=0.2,
                surface=Surface(specular=2.0, shininess=400.0))
    lamp = np.array([0.0, -600.0, 100.0])
    scene = Scene(small_rig.camera, (beam,), (), ambient=0.02, sensor=Sensor(read_noise=0, shot_noise=0),
                  lamps=(Lamp(lamp, power=0.3),))
    image = render_radiance(scene, lit=frozenset())
    # Independently: round the beam's middle, the surface point whose normal bisects the
    # directions to the lamp and to the camera.
    phi = np.linspace(0, 2 * math.pi, 20000)
    normal = np.stack([np.zeros_like(phi), np.cos(phi), np.sin(phi)], axis=1)
    p = beam.centre_mm + beam.radius_mm * normal
    half = unit((lamp - p) / np.linalg.norm(lamp - p, axis=1, keepdims=True)
                - p / np.linalg.norm(p, axis=1, keepdims=True))
    best = p[np.argmax(np.einsum("ij,ij->i", normal, half))]
    u, v = small_rig.camera.project(best[None])[0]
    column = image[:, int(round(u))]
    assert abs(int(np.argmax(column)) - v) <= 1.5  # the glint's row, to a pixel and a half
