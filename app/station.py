"""The station: config in, components started in order and stopped in reverse (as
Moonraker's components are), each measured frame handed once, typed, to its subscribers.

    camera -> pipeline -> (loop, recorder, stream, 3-D scene) ; loop -> controllers -> arms

Components, in start order: audit log, simulation (when the controllers are ``sim://``),
controllers (one for both arms, or one per arm), camera (and its trigger, with a hardware
trigger), recorder, approval loop, 3-D scene, guided calibration, frame pipeline, watchdog;
then what the server attaches (``attach``: the stream hub). Each has a ``name``, ``start()``
and ``stop()``; they stop in reverse order, the arms halted first. A failure while stopping
one is logged, recorded and kept in ``stop_errors``, and the others still stop. The core
never imports the web edge (``app/api``).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol


from app.audit import AuditLog
from app.darkframes import AutoDark
from app.guided_calibration import CalibrationSession
from app.config import CameraConfig, LoopSettings, StationConfig, arm_transforms
from app.frames import FramePipeline, MeasuredFrame
from app.loop import IDLE, ApprovalLoop, State
from hardware.camera import CameraSource, OpenCVCamera, Recorder, ReplaySource
from hardware.controllers import Controller, Controllers
from hardware.lighting import Lighting, LitFrames
from hardware.line import LinkError
from hardware.link import ControllerLink
from hardware.sim.station import sim_name
from vision.calibration import Calibration
from vision.geometry import Transform
from vision.measure import Pipeline
from vision.planner import reference_direction

log = logging.getLogger("trussalign")


class Component(Protocol):
    name: str

    def start(self) -> None: ...

    def stop(self) -> None: ...


@dataclass
class Device:
    """A device or resource as a component: how it starts and how it stops."""

    name: str
    start: Callable[[], None]
    stop: Callable[[], None]


def _nothing() -> None:
    pass


def arm_base_poses(config: StationConfig) -> dict[str, Transform]:
    """Each arm's base pose in the camera frame: the config's ``[arms]``; for an arm it
    does not give, on the simulated station, the simulated arm's true pose; else none (no
    move of it approved)."""
    poses = arm_transforms(config)
    if config.simulated:
        from hardware.sim import DEFAULT_T_CAM_BASE

        return {**DEFAULT_T_CAM_BASE, **poses}
    return poses


def reconcile(controllers: Controllers, audit: AuditLog, loop: ApprovalLoop) -> None:
    """What the last run left: an e-stopped or alarmed controller stays so (latched); every
    command of the audit log without an outcome (a kill mid-move) is asked of its
    controller (unless that controller has restarted since: then its fate is unknown),
    recorded as ``interrupted``, and makes the station start in fault."""
    controller = controllers.read_status()
    if controller["state"] == "alarm":
        if controller["alarm"] == "estop":
            loop.start_stopped(State.ESTOPPED, "the controller is e-stopped (pressed before this start)")
        else:
            loop.start_stopped(State.FAULT, f"the controller is in alarm: {controller['alarm']}")
    interrupted = []
    for c in audit.unfinished_commands():
        state = None
        if c["seq"] is not None and c["arm"] in controllers.arms:
            now_boot = getattr(controllers.controller_of(c["arm"]), "boot", None)
            if c.get("boot") and now_boot and c["boot"] != now_boot:
                state = f"unknown: the controller restarted since (boot {c['boot']} -> {now_boot})"
            else:
                state = controllers.query(int(c["seq"]), c["arm"])
        audit.record("interrupted", proposal_id=c["proposal_id"], move_id=c["move_id"], step=c["step"], arm=c["arm"],
                     seq=c["seq"], controller_state=state or "no answer")
        interrupted.append(f"move {c['move_id']} step {c['step'] + 1} of arm {c['arm']}: "
                           f"{state or 'no answer'} at the controller")
    if interrupted and loop.state != State.ESTOPPED:
        loop.start_stopped(State.FAULT, "interrupted by the last stop: " + "; ".join(interrupted)
                           + "; check the beams, then release")


def sim_controllers(config: StationConfig) -> dict[str, tuple[str, ...] | None]:
    """The simulated controllers to start: name -> the arms it drives (None: the arms no
    ``[arms.L] controller`` names); the name "" is the simulation's own."""
    out: dict[str, tuple[str, ...] | None] = {}
    for arm, url in config.controller_urls().items():
        name = sim_name(url)
        if not arm:
            out[name] = None
        elif out.get(name, ()) is not None:
            out[name] = (*out.get(name, ()), arm)
    return out


def loop_settings(config: StationConfig, calibration: Calibration) -> LoopSettings:
    """The approval loop's settings from the config's ``alignment``, ``limits`` and ``loop``."""
    return LoopSettings(config.alignment, config.limits, config.loop, reference_direction(calibration),
                        calibration.predicted_sigma)


class Watchdog:
    """Looks at the frames and the controllers a few times a second: a frame too old for
    the camera's own pace (camera lost, pipeline stuck), a dead frame thread, an overdue verification or a
    controller's restart or silence (``unresponsive``), or a step of the frames' path failing
    on every frame (``failing``) makes the loop ``fault``."""

    name = "watchdog"

    def __init__(self, frames: FramePipeline, loop: ApprovalLoop, controllers: Controllers, camera: CameraSource,
                 period_s: float = 0.1):
        self.frames, self.loop, self.controllers, self.camera = frames, loop, controllers, camera
        self.period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)

    def _run(self) -> None:
        frames, loop, controllers = self.frames, self.loop, self.controllers
        while not self._stop.wait(self.period_s):
            try:
                if not frames.alive and not self._stop.is_set():
                    loop.fault(frames.error or "the frame thread ended")
                why = controllers.restart or controllers.unresponsive or frames.failing
                if why:
                    loop.fault(why)
                loop.check(frames.error, camera_making_s=self.camera.making_s())
            except Exception as exc:  # the watchdog itself failing is a fault too
                log.exception("the watchdog failed")
                loop.fault(f"the watchdog failed: {exc!r}")


def open_camera(c: CameraConfig, trigger: str) -> CameraSource:
    """A real camera source from ``[camera]``: a GenICam camera (``pylon://``, ``genicam://``)
    or OpenCV's capture of a device, path or URL; ``trigger`` as the station resolved it."""
    if c.source.lower().startswith(("pylon://", "genicam://")):
        from hardware.genicam import GenTLCamera, PylonCamera, Settings

        settings = Settings(trigger=trigger, exposure_us=c.exposure_us, gain_db=c.gain_db,
                            pixel_format=c.pixel_format, width=c.width, height=c.height, offset_x=c.offset_x,
                            offset_y=c.offset_y, queue=c.queue, features=dict(c.features))
        scheme, serial = c.source.split("://", 1)
        return PylonCamera(serial, settings) if scheme.lower() == "pylon" else GenTLCamera(serial, c.producer, settings)
    dev = int(c.source) if c.source.isdigit() else c.source
    return OpenCVCamera(dev, width=c.width, height=c.height, fps=c.rate_hz, exposure_us=c.exposure_us,
                        gain_db=c.gain_db, queue=c.queue, channel=c.channel)


class Station:
    """Owns the components; see the module docstring.

    Args:
        config: The station config.
        data_dir: Folder of the audit log (default: the config's ``data_dir``).
        method: ``fit`` or ``corners``; the beams' radius comes from the config.
        viser: ``(host, port)`` of the live 3-D view, or None for none (``/scene.glb`` stays).
    """

    def __init__(self, config: StationConfig, data_dir: str | Path | None = None, *, method: str = "fit",
                 viser: tuple[str, int] | None = None):
        self.config = config
        self.data_dir = Path(config.data_dir if data_dir is None else data_dir)
        self.method = method
        self.viser = viser
        self.components: list[Component] = []
        self.stop_errors: list[str] = []
        self.sim = None

    def _add(self, component):
        component.start()
        self.components.append(component)
        return component

    def start(self) -> "Station":
        """Start every component in order; on a failure, stop those started and raise."""
        try:
            self._start()
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self) -> None:
        from app.scene3d import LiveScene, StationScene

        c = self.config
        self.audit = AuditLog(self.data_dir / "audit.sqlite3")
        self._add(Device("audit", _nothing, self.audit.close))
        self.audit.record("station", phase="start", simulated=c.simulated, serial=c.serial.url)
        if c.simulated:
            from hardware.sim import start_sim_station

            # sim://NAME names a controller; a bare sim:// takes the first free name (tests run several).
            self.sim = start_sim_station(**c.sim.model_dump(), rate_hz=c.camera.rate_hz,
                                         name=sim_name(c.serial.url) or None, controllers=sim_controllers(c),
                                         hardware_trigger=c.trigger == "hardware")
            self._add(Device("simulation", _nothing, self.sim.close))
        elif not c.calibration.file:
            raise ValueError("calibration.file: a real station needs its calibration file "
                             "(trussalign calibrate camera, then planes)")
        self.calibration = Calibration.load(c.calibration.file) if c.calibration.file else self.sim.rig.calibration
        self.controllers = Controllers(self._controllers())
        self._add(Device("controllers", self.controllers.connect, self.controllers.close))
        self.lighting = Lighting(self.controllers.set_projector,
                                 frozenset(self.controllers.projectors or c.projectors.enabled),
                                 latency_s=c.projectors.latency_ms / 1000.0, trigger_period_s=self._trigger_period_s)
        self.lighting.set(frozenset(c.projectors.enabled))
        self.camera = self._camera()
        self._add(Device("camera", _nothing, self.camera.close))
        if c.trigger == "hardware":
            self._start_trigger()
        self.frames = FramePipeline(self.camera, self._pipeline(self.method), on_error=self._record_error)
        self.loop = ApprovalLoop(self.controllers, arm_base_poses(c), loop_settings(c, self.calibration), self.audit)
        self.frames.subscribe(self.loop.on_frame)
        if c.camera.background_subtraction == "auto" and isinstance(self.camera, LitFrames):
            self.frames.subscribe(AutoDark(self.camera, idle=lambda m: self.loop.state in IDLE
                                           and m.captured > self.loop.resumed_at).on_frame)
        reconcile(self.controllers, self.audit, self.loop)
        if c.camera.record:
            self.recorder = Recorder(c.camera.record)
            self.frames.subscribe(lambda m: self.recorder.write(m.frame, m.json))
            self._add(Device("recorder", _nothing, self.recorder.close))
        scene_args = dict(calibration=self.calibration, frames=self.frames, loop=self.loop,
                          radius_mm=c.beam_radius_mm or 25.0)
        self.scene = LiveScene(host=self.viser[0], port=self.viser[1], **scene_args) if self.viser \
            else StationScene(**scene_args)
        self.calibration_session = CalibrationSession(
            frames=self.frames, loop=self.loop, lighting=self.lighting, audit=self.audit, calibration=self.calibration,
            projectors_enabled=c.projectors.enabled, data_dir=self.data_dir, board_holder=self.sim)
        self.watchdog = Watchdog(self.frames, self.loop, self.controllers, self.camera)
        # The consumers first, so that none misses a frame; the pipeline, then its watchdog, last.
        for component in (self.loop, self.scene, self.calibration_session, self.frames, self.watchdog):
            self._add(component)

    def attach(self, component: Component) -> Component:
        """Start a component from outside the core (the server's stream hub) with the station
        started; it is stopped with the others, first (the last started)."""
        return self._add(component)

    def _controllers(self) -> list[tuple[Controller, tuple[str, ...]]]:
        """A controller per distinct URL, with the arms the config names for it."""
        c = self.config
        by_url: dict[str, list[str]] = {}
        for arm, url in c.controller_urls().items():
            if self.sim is not None:
                url = f"sim://{sim_name(url) or self.sim.name}"
            by_url.setdefault(url, [])
            if arm:
                by_url[url].append(arm)
        out: list[tuple[Controller, tuple[str, ...]]] = []
        for url, arms in by_url.items():
            if url.lower().startswith("ur://"):
                from hardware.ur import URController

                if len(arms) != 1:
                    raise ValueError(f"controller {url!r}: a Universal Robots arm drives one arm; name it "
                                     f"in [arms.LABEL] controller")
                out.append((URController(url, arm=arms[0]), tuple(arms)))
                continue
            out.append((ControllerLink(url, reply_timeout_s=c.serial.reply_timeout_s, retries=c.serial.retries,
                                       speed_mm_s=c.sim.speed_mm_s, speed_deg_s=c.sim.speed_deg_s,
                                       heartbeat_ms=c.serial.heartbeat_ms), tuple(arms)))
        return out

    def _pipeline(self, method: str) -> Pipeline:
        limits = self.config.limits
        return Pipeline(self.calibration, method=method, radius_mm=self.config.beam_radius_mm,
                        region_mm=(limits.workspace_min_mm, limits.workspace_max_mm))

    @property
    def _trigger_period_s(self) -> float | None:
        """The controller's trigger period (whole milliseconds), with a hardware trigger."""
        c = self.config
        return round(1000.0 / c.camera.rate_hz) / 1000.0 if c.trigger == "hardware" else None

    def _start_trigger(self) -> None:
        """Start the controller's trigger output, the camera armed: its first frame is the
        first pulse after the count the controller answered last."""
        switch = self.lighting.set(self.lighting.state or frozenset())
        if switch.pulses is None:
            raise ValueError('camera.trigger = "hardware": the controller answered no exposure counter '
                             '(protocol 3 has it); use trigger = "software" or "free"')
        raw = getattr(self.camera, "source", self.camera)
        if hasattr(raw, "pulse_base"):
            raw.pulse_base = switch.pulses[1]
        self.controllers.trigger(round(self._trigger_period_s * 1000))
        self._add(Device("trigger", _nothing, lambda: self.controllers.trigger(0)))

    def _camera(self) -> CameraSource:
        """The camera source; any but a replay with its frames labelled by what was lit
        (``LitFrames``), uncertain ones dropped."""
        config = self.config
        c = config.camera
        source: CameraSource
        if c.source == "sim":
            if self.sim is None:
                raise ValueError('camera.source = "sim" needs the simulated controller (serial.url = "sim://")')
            source = self.sim.camera
        elif c.source.startswith("replay:"):
            return ReplaySource(c.source[len("replay:"):], rate_hz=c.rate_hz, channel=c.channel)
        else:
            source = open_camera(c, config.trigger)
        return LitFrames(source, self.lighting, background=c.background_subtraction is True,
                         lit_state=frozenset(config.projectors.enabled))

    def _record_error(self, what: str) -> None:
        self.audit.record("pipeline_error", error=what)

    @property
    def latest(self) -> MeasuredFrame | None:
        """The newest measured frame."""
        return self.frames.latest

    def apply_config(self, config: StationConfig, sections: list[str]) -> None:
        """Take a new config; of it, ``alignment``, ``limits`` and ``loop`` apply at once."""
        self.loop.apply_settings(loop_settings(config, self.calibration), sections)
        self.config = config

    def set_method(self, method: str) -> None:
        """Switch the axis method (``fit`` or ``corners``) from the next frame on; the open
        proposal, measured the other way, goes stale."""
        self.frames.set_pipeline(self._pipeline(method))
        self.method = method
        self.loop.invalidate(f"the axis method changed to {method}")

    def stop(self) -> None:
        """Halt the arms' motion, then stop every component started, in reverse order. A
        controller that does not answer is not asked (its requests would each wait out their
        retries): its own dead-man heartbeat halts it once this host's heartbeat ends."""
        controllers = getattr(self, "controllers", None)
        if controllers is not None and controllers.arms:
            for c in controllers.controllers:
                if not c.arms:
                    continue
                if c.unresponsive:
                    message = f"arms {', '.join(c.arms)} not halted at stop: {c.unresponsive}"
                    log.error("trussalign: %s", message)
                    self.stop_errors.append(message)
                elif c.connected:
                    self._stop_one(f"arms {', '.join(c.arms)}", c.stop)
        while self.components:
            component = self.components.pop()
            if component.name == "audit":
                self.audit.record("station", phase="stop", errors=self.stop_errors)
            self._stop_one(component.name, component.stop)

    def _stop_one(self, name: str, stop: Callable[[], None]) -> None:
        try:
            stop()
        except (LinkError, OSError, RuntimeError, ValueError) as exc:
            message = f"stopping {name} failed: {exc}"
            log.error("trussalign: %s", message)
            self.stop_errors.append(message)
            audit = getattr(self, "audit", None)
            if name != "audit" and isinstance(audit, AuditLog):
                try:
                    audit.record("stop_error", component=name, error=str(exc))
                except Exception:  # the log itself may be what failed; it was logged above
                    log.exception("trussalign: could not record the stop failure")
