"""The simulated station: the default rig's beams in two simulated arms, a controller
behind a real serial device (a pseudo-terminal), the camera that renders them, and a
calibration board that a simulated person holds up when asked.

A started simulation is reached by its serial URL, ``sim://`` (or ``sim://NAME`` for a
second one), through pyserial's URL mechanism like any other port (``protocol_sim.py``):
the host opens the controller's pseudo-terminal exactly as it would open ``/dev/ttyUSB0``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from hardware.sim.arms import SimArms
from hardware.sim.camera import FreeRunningCamera, Light, SimCamera
from hardware.sim.controller import FirmwareLimits, SimController
from vision.geometry import Transform, perpendicular_basis, rotation_about, unit
from vision.render import Beam, Board, Scene, Surface
from vision.rigs import Rig, camera_board, misaligned_beam, plane_board, reference_bar, station_rig

# Running simulations by name, and their controllers by the name in their URL
# (``sim://NAME``; a bare ``sim://`` is the first free "station", "station-2", ...).
_RUNNING: dict[str, "SimStation"] = {}
_CONTROLLERS: dict[str, SimController] = {}

# Where the simulated arms' bases stand, seen from the camera (the hand-eye truth):
# L's base up and to the left, turned 90 deg about the camera's x; K's mirrored.
DEFAULT_T_CAM_BASE = {
    "L": Transform(rotation_about(np.array([1.0, 0, 0]), math.radians(90)), np.array([-520.0, 300.0, 520.0])),
    "K": Transform(rotation_about(np.array([0, 1.0, 0]), math.radians(180)) @
                   rotation_about(np.array([1.0, 0, 0]), math.radians(90)), np.array([520.0, 300.0, 520.0])),
}


def beam_frame(centre_mm: np.ndarray, direction: np.ndarray) -> Transform:
    """``T_cam_beam``: the beam frame's x axis along the beam, origin at its middle."""
    x = unit(direction)
    y, z = perpendicular_basis(x)
    return Transform(np.column_stack([x, y, z]), np.asarray(centre_mm, dtype=float))


@dataclass
class SimStation:
    """Everything simulated, wired together.

    Attributes:
        rig: The station design (camera, projectors, beams' size).
        arms: The beams' poses in their arms.
        controllers: Each controller by the name in its URL; the first switches the projectors.
        camera: The rendering camera.
    """

    rig: Rig
    arms: SimArms
    controllers: dict[str, SimController]
    camera: SimCamera | FreeRunningCamera
    wall: bool
    name: str = "station"
    board: Board | None = None
    bar: Beam | None = None  # a reference bar laid across the planes (calibrate verify), in place of the beams
    surface: Surface | None = None  # the beams' (a texture: ``[sim] texture``); None: clean matte paint
    room_light: float | None = None  # the room's light (the scene's ambient); None: the rig's

    @property
    def controller(self) -> SimController:
        """The first controller (the one of both arms, when there is one)."""
        return next(iter(self.controllers.values()))

    @property
    def port(self) -> str:
        """The first controller's pseudo-terminal."""
        return self.controller.pty_path

    @property
    def url(self) -> str:
        """The first controller's serial URL (pyserial), ``sim://NAME``."""
        return f"sim://{next(iter(self.controllers))}"

    def url_of(self, arm: str) -> str:
        """The serial URL of the controller of ``arm``."""
        return next(f"sim://{n}" for n, c in self.controllers.items() if arm in c.labels)

    def set_board(self, board: Board | None) -> None:
        """Put a calibration board in the scene (None takes it, and a bar, away); the camera renders anew."""
        self.board = board
        if board is None:
            self.bar = None
        self.arms.version += 1

    def hold_bar(self, rng: np.random.Generator) -> None:
        """Lay a straight reference bar across every light plane (the beams out of the way),
        tilted and shifted a little, as a person checking the calibration would."""
        self.bar = reference_bar(self.rig, rng, max_tilt_deg=2.0, max_shift_mm=10.0)
        self.arms.version += 1

    def hold_board(self, plane: str | None, rng: np.random.Generator, *, cols: int, rows: int,
                   square_mm: float) -> None:
        """Hold a calibration board up at a new pose, whole in view, as a person would:
        anywhere for a camera view (``plane`` None), across light plane ``plane`` else."""
        cam = self.rig.camera
        spec = dict(cols=cols, rows=rows, square_mm=square_mm)
        for _ in range(50):
            if plane is None:
                board = camera_board(self.rig, rng, min_tilt_deg=25, max_tilt_deg=55, **spec)
            else:
                board = plane_board(self.rig, [p.name for p in self.rig.projectors].index(plane), rng, **spec)
            w, h = (board.cols + 1) * board.square_mm, (board.rows + 1) * board.square_mm
            outline = board.t + np.array([[x, y, 0.0] for x in (-20, w + 20) for y in (-20, h + 20)]) @ board.R.T
            uv = cam.project(outline)
            if np.all((uv > 10) & (uv < np.array([cam.width - 10, cam.height - 10]))):
                break
        self.set_board(board)

    def scene(self) -> Scene:
        if self.bar is not None:
            return self.rig.scene((self.bar,), wall=self.wall)
        if self.board is None:
            beams = tuple(replace(b, surface=self.surface) for b in self.arms.beams_cam())
            return self.rig.scene(beams, wall=self.wall, ambient=self.room_light)
        # Calibration is done with the beams out of the way and the room lights on.
        scene = self.rig.scene((), wall=self.wall)
        return replace(scene, board=self.board, ambient=max(scene.ambient, 0.5))

    def close(self) -> None:
        if _RUNNING.get(self.name) is self:
            del _RUNNING[self.name]
        for name, controller in self.controllers.items():
            if _CONTROLLERS.get(name) is controller:
                del _CONTROLLERS[name]
            controller.close()
        self.camera.close()


def sim_name(url: str) -> str:
    """The name in a ``sim://NAME`` URL ("" for a bare ``sim://``)."""
    return url.split("://", 1)[1].strip("/")


def running(url: str) -> SimController:
    """The started simulated controller a ``sim://NAME`` URL names.

    Raises:
        ValueError: none of that name runs in this process.
    """
    name = sim_name(url) or "station"
    if name not in _CONTROLLERS:
        raise ValueError(f"controller {url!r}: no simulated controller {name!r} runs in this process "
                         f"(running: {', '.join(_CONTROLLERS) or 'none'})")
    return _CONTROLLERS[name]


def start_sim_station(*, seed: int = 0, wall: bool = False, rate_hz: float = 15.0,
                      start_tilt_deg: float = 5.0, start_shift_mm: float = 15.0,
                      T_cam_base: dict[str, Transform] | None = None, supersample: int = 1,
                      speed_mm_s: float = 20.0, speed_deg_s: float = 5.0, actuation_error: float = 0.02,
                      faults: dict | None = None, arm_kind: str = "cartesian", motion_log: str = "",
                      limits: FirmwareLimits = FirmwareLimits(), tcp_port: int | None = None,
                      name: str | None = None,
                      controllers: dict[str, tuple[str, ...] | None] | None = None,
                      camera: str = "on-demand", camera_queue: int = 4, camera_exposure_ms: float = 10.0,
                      camera_timestamps: bool = True, projector_latency_ms: float = 20.0,
                      texture: float = 0.0, room_light: float | None = None,
                      hardware_trigger: bool = False) -> SimStation:
    """Start the simulated station, visibly misaligned (seeded), and its pty.

    The keyword arguments up to ``faults`` are the station config's ``[sim]`` section,
    whose keys they share.

    Args:
        seed: Seeds the starting misalignment, the actuation errors and the sensor noise.
        wall: Put the wall behind the beams.
        start_tilt_deg, start_shift_mm: Range of each beam's starting misalignment.
        tcp_port: Also serve the controller on this TCP port (0: any free port).
        faults: The controllers' ``Faults`` to set, by name, and the camera's
            ``camera_loss_at_s`` / ``camera_loss_for_s`` (seconds after start).
        arm_kind: ``cartesian`` (6 degrees of freedom, encoders) or ``joint`` (the
            ``gonio4`` positioner on steppers: 4 degrees of freedom, soft limits, homing).
        motion_log: File to append one JSON line to per motion started, finished or halted.
        tcp_port: Also serve the (first) controller on this TCP port (0: any free port).
        name: The simulation's name, and its single controller's (``sim://NAME``); None:
            "station", or the first free "station-N".
        controllers: Controller name -> the arms it drives (a controller per arm; None:
            the arms no other names; the name "" is ``name``); None: one controller, named
            ``name``, of both arms.
        camera: ``on-demand`` (exposes when read, fast) or ``free-running`` (as a real
            camera: continuous exposures into a queue of ``camera_queue`` buffers, each
            ``camera_exposure_ms`` long, with or without ``camera_timestamps``).
        projector_latency_ms: The projectors' light changes this long after a command.
        texture: The beams' albedo noise (a textured or dirty surface); 0: clean matte paint.
        room_light: The room's light on a white surface (the scene's ambient); None: the rig's.
        hardware_trigger: The free-running camera exposes on the first controller's
            trigger pulses (``TRIG``) instead of on its own.

    Raises:
        ValueError: a simulation or a controller of that name runs already, or an arm
            is driven by no controller or by two.
    """
    if name is None:
        name = next(n for n in ("station", *(f"station-{k}" for k in range(2, 1000)))
                    if n not in _RUNNING and n not in _CONTROLLERS)
    if name in _RUNNING:
        raise ValueError(f"a simulated station {name!r} runs already in this process")
    rig = station_rig()
    rig = replace(rig, sensor=replace(rig.sensor, supersample=supersample))
    rng = np.random.default_rng(seed)
    T_cam_base = dict(DEFAULT_T_CAM_BASE if T_cam_base is None else T_cam_base)
    start = {}
    for label in rig.nominal:
        beam = misaligned_beam(rig, label, rng, max_tilt_deg=start_tilt_deg, max_shift_mm=start_shift_mm)
        start[label] = T_cam_base[label].inverse() @ beam_frame(beam.centre_mm, beam.direction)
    arms = SimArms(T_cam_base, start, radius_mm=rig.beam_radius_mm, length_mm=rig.beam_length_mm)
    served = {name: tuple(rig.nominal)}
    if controllers:
        named = {a for labels in controllers.values() if labels for a in labels}
        served = {(n or name): tuple(labels) if labels is not None else tuple(a for a in rig.nominal if a not in named)
                  for n, labels in controllers.items()}
        served = {n: labels for n, labels in served.items() if labels}
    every = [a for labels in served.values() for a in labels]
    if sorted(every) != sorted(rig.nominal):
        raise ValueError(f"sim controllers {served}: each of the arms {', '.join(rig.nominal)} needs exactly one")
    taken = [n for n in served if n in _CONTROLLERS]
    if taken:
        raise ValueError(f"a simulated controller {taken[0]!r} runs already in this process")
    faults = dict(faults or {})
    loss_at, loss_for = faults.pop("camera_loss_at_s", None), faults.pop("camera_loss_for_s", 1e9)
    made: dict[str, SimController] = {}
    for k, (cname, labels) in enumerate(served.items()):
        # The first controller switches the projectors; each has its own actuation errors.
        controller = SimController(arms, limits=limits, speed_mm_s=speed_mm_s, speed_deg_s=speed_deg_s,
                                   actuation_error=actuation_error, seed=seed + 7919 * k,
                                   projectors=tuple(p.name for p in rig.projectors) if k == 0 else (),
                                   serves=tuple(labels), arm_kind=arm_kind, motion_log=motion_log, name=cname)
        for key, value in faults.items():
            if not hasattr(controller.faults, key):
                raise ValueError(f"sim.faults.{key}: no such fault")
            setattr(controller.faults, key, value)
        controller.start_pty()
        made[cname] = controller
    first = next(iter(made.values()))
    if tcp_port is not None:
        first.start_tcp(tcp_port)
    station = SimStation(rig, arms, made, None, wall, name,
                         surface=Surface(seed=seed, texture=texture, texture_mm=2.5) if texture else None,
                         room_light=room_light)
    first.light = Light(tuple(first.projectors), projector_latency_ms / 1000.0)
    common = dict(scene_fn=station.scene, version_fn=lambda: arms.version, light=first.light, rate_hz=rate_hz,
                  seed=seed + 1, loss=None if loss_at is None else (time.time() + loss_at, time.time() + loss_at + loss_for))
    if camera == "free-running":
        station.camera = FreeRunningCamera(**common, queue=camera_queue, exposure_s=camera_exposure_ms / 1000.0,
                                           timestamps=camera_timestamps,
                                           pulses=first.pulses if hardware_trigger else None)
    elif camera == "on-demand":
        if hardware_trigger:
            raise ValueError('camera.trigger = "hardware": the on-demand simulated camera has no trigger input '
                             '(sim.camera = "free-running" has)')
        station.camera = SimCamera(**common)
    else:
        raise ValueError(f"sim.camera: expected on-demand or free-running, got {camera!r}")
    _RUNNING[name] = station
    _CONTROLLERS.update(made)
    return station
