"""Built-in rigs: the 1988 thesis rig as published, and this project's default station.

A rig is the physical design (camera, projectors, beams' size, an optional wall); its
true calibration follows from it. The bench, the tests and the simulated station pose
beams in a rig and render them with ``vision.render``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from vision.calibration import Calibration, Camera, LightPlane
from vision.geometry import perpendicular_basis, rotation_about, unit
from vision.render import Beam, Board, Projector, Scene, Wall, render
from vision.sensor import Sensor
from vision.calibration.targets import Target


@dataclass(frozen=True)
class Rig:
    """A station design.

    Attributes:
        name: ``"thesis"`` or ``"station"``.
        camera: The true camera.
        projectors: One per light plane; ``labels[i]`` is the beam plane ``i`` falls on.
        labels: Beam label of each projector's plane.
        beam_radius_mm: Radius of the beams.
        beam_length_mm: Length of the beams.
        nominal: For each beam label, its aligned pose ``(centre_mm, direction)``.
        sensor: Noise and quantisation of the camera.
        ambient: Ambient radiance of a white surface (fraction of full scale).
        wall: The surface behind the beams, when the scene asks for one.
    """

    name: str
    camera: Camera
    projectors: tuple[Projector, ...]
    labels: tuple[str, ...]
    beam_radius_mm: float
    beam_length_mm: float
    nominal: dict[str, tuple[np.ndarray, np.ndarray]]
    sensor: Sensor
    ambient: float
    wall: Wall | None

    @property
    def calibration(self) -> Calibration:
        """The rig's true calibration (what a perfect calibration procedure would find)."""
        planes = tuple(
            LightPlane(p.name, label, unit(p.normal), np.array(p.position_mm, dtype=float),
                       p.sheet_sd_mm)
            for p, label in zip(self.projectors, self.labels)
        )
        return Calibration(self.camera, planes)

    def beam(self, label: str, *, centre_mm: np.ndarray | None = None,
             direction: np.ndarray | None = None) -> Beam:
        """A beam of this rig, at its nominal pose unless given."""
        c0, d0 = self.nominal[label]
        return Beam(
            label,
            np.asarray(c0 if centre_mm is None else centre_mm, dtype=float),
            unit(d0 if direction is None else direction),
            self.beam_radius_mm,
            self.beam_length_mm,
        )

    def scene(self, beams: tuple[Beam, ...], *, wall: bool = False,
              ambient: float | None = None) -> Scene:
        """The scene of these beams in this rig."""
        if wall and self.wall is None:
            raise ValueError(f"rig {self.name!r} has no wall")
        return Scene(
            camera=self.camera,
            beams=beams,
            projectors=self.projectors,
            wall=self.wall if wall else None,
            ambient=self.ambient if ambient is None else ambient,
            sensor=self.sensor,
        )


# The thesis rig, in the thesis' frame T: camera centre at the origin, light planes
# y = 500 and y = 637 mm (the far one 637 mm along the stripe normal), projectors on the
# y axis, the beam parallel to y. The camera is turned by THESIS_TILT_DEG about x toward
# the stripes; x stays the image's horizontal.
THESIS_TILT_DEG = 34.0
THESIS_PLANES_MM = (500.0, 637.0)
THESIS_BEAM_Z_MM = 780.0


def thesis_R_cam_T() -> np.ndarray:
    """Rotation taking thesis-frame vectors to camera-frame vectors (rows: camera axes in T)."""
    phi = math.radians(THESIS_TILT_DEG)
    return np.array([
        [1.0, 0.0, 0.0],
        [0.0, math.cos(phi), -math.sin(phi)],
        [0.0, math.sin(phi), math.cos(phi)],
    ])


def thesis_rig() -> Rig:
    """The 1988 rig: 25.4 mm lens, 0.0275 mm pixels, 320x240, 16 grey levels, 50 mm beam."""
    f_px = 25.4 / 0.0275
    camera = Camera(320, 240, np.array([[f_px, 0, 159.5], [0, f_px, 119.5], [0, 0, 1.0]]), np.zeros(5))
    r = thesis_R_cam_T()
    y_axis_cam = r @ np.array([0.0, 1.0, 0.0])
    projectors = tuple(
        Projector(name, r @ np.array([0.0, m, 0.0]), y_axis_cam, thickness_mm=5.0, edge_mm=0.8, power=0.85)
        for name, m in zip(("L1", "L2"), THESIS_PLANES_MM)
    )
    centre_T = np.array([0.0, sum(THESIS_PLANES_MM) / 2, THESIS_BEAM_Z_MM])
    return Rig(
        name="thesis",
        camera=camera,
        projectors=projectors,
        labels=("L", "L"),
        beam_radius_mm=25.0,
        beam_length_mm=400.0,
        nominal={"L": (r @ centre_T, y_axis_cam)},
        sensor=Sensor(read_noise=0.02, shot_noise=0.01, grey_levels=16, supersample=4),
        ambient=0.1,
        wall=None,
    )


def thesis_direction(alpha_deg: float, beta_deg: float) -> np.ndarray:
    """Beam direction in the camera frame for the thesis' Table 1 angles.

    ALPHA turns the beam about the thesis' x axis (horizontal, perpendicular to the beam),
    then BETA about its z axis: ``d_T = Rz(BETA) Rx(ALPHA) y``.
    """
    a, b = math.radians(alpha_deg), math.radians(beta_deg)
    d_T = np.array([-math.sin(b) * math.cos(a), math.cos(b) * math.cos(a), math.sin(a)])
    return thesis_R_cam_T() @ d_T


def thesis_angles_deg(direction_cam: np.ndarray) -> tuple[float, float]:
    """Inverse of ``thesis_direction``: (ALPHA, BETA) in degrees of a camera-frame direction."""
    d = thesis_R_cam_T().T @ unit(direction_cam)
    if d[1] < 0:
        d = -d
    return math.degrees(math.asin(np.clip(d[2], -1, 1))), math.degrees(math.atan2(-d[0], d[1]))


def _two_beam_rig(name: str, camera: Camera, planes_x_mm: tuple[float, ...], projector_yz_mm: tuple[float, float],
                  beam_x_mm: float, depth_mm: float, length_mm: float, wall_mm: float) -> Rig:
    """Two 50 mm beams along x at ``depth_mm``, L at ``-beam_x_mm`` and K at ``+beam_x_mm``,
    and four light planes x = const (L1, L2, K1, K2) from projectors above and in front."""
    x_axis = np.array([1.0, 0.0, 0.0])
    projectors = tuple(
        Projector(label, np.array([x, *projector_yz_mm]), x_axis, thickness_mm=2.5, edge_mm=0.5, power=0.8)
        for label, x in zip(("L1", "L2", "K1", "K2"), planes_x_mm)
    )
    return Rig(
        name=name,
        camera=camera,
        projectors=projectors,
        labels=("L", "L", "K", "K"),
        beam_radius_mm=25.0,
        beam_length_mm=length_mm,
        nominal={"L": (np.array([-beam_x_mm, 0.0, depth_mm]), x_axis), "K": (np.array([beam_x_mm, 0.0, depth_mm]), x_axis)},
        sensor=Sensor(read_noise=0.01, shot_noise=0.01, grey_levels=256, supersample=2),
        ambient=0.08,
        wall=Wall(np.array([0.0, 0.0, wall_mm]), np.array([0.0, 0.0, -1.0]), albedo=0.5),
    )


def station_rig() -> Rig:
    """This project's default station: two beams end to end, four stripes, one camera.

    A 1280x1024 camera (f = 900 px, barrel distortion) looks along z at two 50 mm beams
    lying along x at 520 mm, L on the left and K on the right with a 40 mm gap at the
    joint. Four parallel light planes x = -320, -150, 150, 320 mm come from projectors
    above and in front of the beams; a wall may stand 380 mm behind them. The planes sit
    16 to 32 deg off the camera's rays, the triangulation angle that sets depth resolution
    (pixel footprint / tan(angle), as in the 1984 CMU sensor).
    """
    camera = Camera(1280, 1024, np.array([[900.0, 0, 641.7], [0, 900.0, 509.8], [0, 0, 1.0]]),
                    np.array([-0.12, 0.03, 0.0004, -0.0003, 0.0]))
    return _two_beam_rig("station", camera, (-320.0, -150.0, 150.0, 320.0), (-330.0, 100.0), 210.0, 520.0, 380.0, 900.0)


def wide_rig() -> Rig:
    """A wide-angle station with strong barrel distortion, its stripes toward the image's
    edges: a 1280x1024 camera (f = 640 px, k1 = -0.3) 480 mm from two beams along x, the
    four light planes at x = -400, -220, 220, 400 mm, where the lens bends most."""
    camera = Camera(1280, 1024, np.array([[640.0, 0, 636.2], [0, 640.0, 515.3], [0, 0, 1.0]]),
                    np.array([-0.30, 0.09, -0.0006, 0.0004, -0.012]))
    return _two_beam_rig("wide", camera, (-400.0, -220.0, 220.0, 400.0), (-300.0, 90.0), 250.0, 480.0, 400.0, 850.0)


def reference_bar(rig: Rig, rng: np.random.Generator, *, max_tilt_deg: float = 3.0,
                  max_shift_mm: float = 15.0) -> Beam:
    """A straight reference bar of the rig's beam radius laid across all its light planes
    (centred between the beams, along their mean direction, reaching 60 mm past the outer
    planes), tilted and shifted a little at random, for ``calibrate verify``."""
    centre0 = np.mean([c for c, _ in rig.nominal.values()], axis=0)
    d0 = unit(np.sum([d for _, d in rig.nominal.values()], axis=0))
    e1, e2 = perpendicular_basis(d0)
    axis = unit(rng.normal() * e1 + rng.normal() * e2)
    d = rotation_about(axis, math.radians(rng.uniform(0, max_tilt_deg))) @ d0
    centre = centre0 + rng.uniform(-max_shift_mm, max_shift_mm) * e1 + rng.uniform(-max_shift_mm, max_shift_mm) * e2
    span = max(abs(p.offset_mm - centre0 @ p.normal) for p in rig.calibration.planes)
    return Beam("bar", centre, d, rig.beam_radius_mm, 2 * span + 120.0)


def bar_frames(rig: Rig, n: int, rng: np.random.Generator) -> list[tuple[Beam, np.ndarray]]:
    """``n`` renders of the reference bar (``reference_bar``) at random poses, with the bar of each."""
    out = []
    for _ in range(n):
        bar = reference_bar(rig, rng)
        out.append((bar, render(rig.scene((bar,)), rng)))
    return out


def misaligned_beam(rig: Rig, label: str, rng: np.random.Generator, *,
                    max_tilt_deg: float, max_shift_mm: float) -> Beam:
    """A beam of ``rig`` tilted and shifted at random from its nominal pose.

    The tilt is about a random axis perpendicular to the nominal direction, through the
    beam's centre, uniform in [0, max_tilt_deg]; the shift is uniform in
    [-max_shift_mm, max_shift_mm] along each of the two axes perpendicular to the beam.
    """
    c0, d0 = rig.nominal[label]
    e1, e2 = perpendicular_basis(unit(d0))
    azimuth = rng.uniform(0, 2 * math.pi)
    tilt_axis = math.cos(azimuth) * e1 + math.sin(azimuth) * e2
    direction = rotation_about(tilt_axis, math.radians(rng.uniform(0, max_tilt_deg))) @ d0
    centre = c0 + rng.uniform(-max_shift_mm, max_shift_mm) * e1 + rng.uniform(-max_shift_mm, max_shift_mm) * e2
    return rig.beam(label, centre_mm=centre, direction=direction)


def board_at(rng: np.random.Generator, centre_mm: np.ndarray, *, cols: int = 9, rows: int = 6,
             square_mm: float = 30.0, min_tilt_deg: float = 10.0, max_tilt_deg: float = 40.0,
             texture: np.ndarray | None = None, circles: str | None = None, circle_radius_mm: float = 0.0):
    """A calibration target centred at ``centre_mm``, tilted at random (facing the camera):
    a checkerboard, or with ``circles`` a circle grid (``Board``)."""
    axis = unit(np.array([rng.normal(), rng.normal(), 0.0]))
    R = rotation_about(axis, math.radians(rng.uniform(min_tilt_deg, max_tilt_deg)))
    R = R @ rotation_about(np.array([0, 0, 1.0]), math.radians(rng.uniform(-20, 20)))
    board = Board(R, np.zeros(3), cols, rows, square_mm, texture=texture, circles=circles,
                  circle_radius_mm=circle_radius_mm)
    size = np.array([*board.target().size_mm(), 0.0])
    return replace(board, t=centre_mm - R @ (size / 2))


def charuco_texture(board, px_per_square: int = 64) -> np.ndarray:
    """The darkness (0 white, 1 black) of an OpenCV ChArUco board's printout, for ``Board.texture``."""
    cols, rows = board.getChessboardSize()
    img = board.generateImage((cols * px_per_square, rows * px_per_square), marginSize=0)
    return 1.0 - img.astype(np.float32) / 255.0


def camera_board(rig: Rig, rng: np.random.Generator, *, toward_edge: bool = False, **board):
    """A checkerboard at a random pose in front of the rig's camera, for its calibration;
    ``toward_edge``: centred near the image's left or right edge, so part of it is out of view."""
    nominal = np.mean([c for c, _ in rig.nominal.values()], axis=0)
    c = nominal + np.array([rng.uniform(-250, 250), rng.uniform(-150, 150), rng.uniform(-80, 230)]) * (nominal[2] / 520)
    if toward_edge:
        w, h = rig.camera.width, rig.camera.height
        edge_px = np.array([[w * rng.choice([0.06, 0.94]), h * rng.uniform(0.2, 0.8)]])
        c = c[2] * np.append(rig.camera.undistort(edge_px)[0], 1.0)
    return board_at(rng, c, **board)


def plane_board(rig: Rig, index: int, rng: np.random.Generator, **board):
    """A checkerboard crossed by projector ``index``'s light plane, at a random depth and tilt;
    it sits toward the image centre from the plane, so that all of it stays in view."""
    proj = rig.projectors[index]
    nominal = np.mean([c for c, _ in rig.nominal.values()], axis=0)
    crossing = nominal + (proj.normal @ (proj.position_mm - nominal)) * proj.normal
    inward = -np.sign(proj.normal @ crossing) * proj.normal
    # A board's centre 40 to 110 mm inward of the plane for the 300 mm wide 9x6 board, in
    # proportion for another: the stripe crosses it at a fifth to a third of its width.
    width = Target(board.get("circles") or "checkerboard", board.get("cols", 9), board.get("rows", 6),
                   board.get("square_mm", 30.0)).size_mm()[0]
    c = crossing + inward * rng.uniform(40, 110) * width / 300.0 + np.array([0, rng.uniform(-60, 60), rng.uniform(-70, 180)])
    return board_at(rng, c, **{"max_tilt_deg": 30.0, **board})


def camera_calibration_views(rig: Rig, rng: np.random.Generator, n: int, *, toward_edges_every: int = 0,
                             **board) -> list[tuple[str, np.ndarray]]:
    """``n`` renders of a checkerboard at varied poses in front of the rig's camera (projectors off);
    every ``toward_edges_every``-th one (0: none) partly out of view (``camera_board``)."""
    views = []
    for k in range(n):
        edge = toward_edges_every > 0 and k % toward_edges_every == 0
        scene = replace(rig.scene(()), board=camera_board(rig, rng, toward_edge=edge, **board), ambient=0.7)
        views.append((f"view{k:02d}", render(scene, rng, lit=frozenset())))
    return views


def plane_calibration_views(rig: Rig, index: int, rng: np.random.Generator, n: int,
                            **board) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``n`` (lit, dark) render pairs of a checkerboard crossed by projector ``index``'s stripe."""
    proj = rig.projectors[index]
    views = []
    for k in range(n):
        scene = replace(rig.scene(()), board=plane_board(rig, index, rng, **board), ambient=0.3)
        views.append((f"{proj.name}-{k}", render(scene, rng, lit=frozenset({proj.name})),
                      render(scene, rng, lit=frozenset())))
    return views
