"""The station: config in, components started and stopped in order (as Moonraker's
components are), one frame at a time through the pipeline into the approval loop.

    frame -> stripes -> points -> axes -> proposal -> approval -> serial -> arms -> next frame
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.audit import AuditLog
from app.config import StationConfig, arm_transforms, start_simulation
from app.loop import ApprovalLoop, LoopSettings
from hardware.camera import (BackgroundSubtraction, CameraError, CameraSource, Frame, OpenCVCamera, Recorder,
                             ReplaySource)
from hardware.link import ControllerLink, LinkError
from hardware.sim import SimStation
from vision.calibration import Calibration
from vision.measure import Measurement, Pipeline
from vision.planner import Axis, misalignment, reference_direction


def measured_misalignment(m: Measurement) -> dict[str, float] | None:
    """The misalignment of a frame's two beams, or None unless both were found."""
    found = [c for c in m.cylinders if c.found]
    if len(found) != 2 or len(m.cylinders) != 2:
        return None
    a, b = (Axis(c.label, np.asarray(c.axis_points_mm), np.asarray(c.direction)) for c in found)
    return misalignment(a, b)


@dataclass(frozen=True)
class Latest:
    """The newest measured frame."""

    frame: Frame
    measurement: Measurement
    json: dict
    measured_at: float


class Station:
    """Owns the camera, the pipeline, the serial link and the approval loop.

    Args:
        config: The station config.
        data_dir: Folder of the audit log (default: the config's ``data_dir``).
        method: ``fit`` or ``corners``; the beams' radius comes from the config.
    """

    def __init__(self, config: StationConfig, data_dir: str | Path | None = None, *, method: str = "fit"):
        self.config = config
        self.data_dir = Path(config.data_dir if data_dir is None else data_dir)
        self.method = method
        self.sim: SimStation | None = None
        self.link: ControllerLink | None = None
        self.camera: CameraSource | None = None
        self.pipeline: Pipeline | None = None
        self.loop: ApprovalLoop | None = None
        self.audit: AuditLog | None = None
        self.recorder: Recorder | None = None
        self.latest: Latest | None = None
        self.frame_rate_hz = 0.0
        self.camera_error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.new_frame = threading.Condition()

    def start(self) -> "Station":
        c = self.config
        self.audit = AuditLog(self.data_dir / "audit.sqlite3")
        if c.simulated:
            self.sim = start_simulation(c)
            url = self.sim.port
            calibration = self.sim.rig.calibration
        else:
            url = c.serial.url
            calibration = Calibration.load(c.calibration.file)
        if c.calibration.file:
            calibration = Calibration.load(c.calibration.file)
        self.calibration = calibration
        self.link = ControllerLink(url, reply_timeout_s=c.serial.reply_timeout_s, retries=c.serial.retries,
                                   speed_mm_s=c.sim.speed_mm_s, speed_deg_s=c.sim.speed_deg_s)
        self.link.connect()
        names = self.link.info.get("projectors", "").split(",") if self.link.info.get("projectors") else c.projectors.enabled
        for name in names:
            self.link.set_projector(name, name in c.projectors.enabled)
        self.camera = self._camera()
        self.pipeline = Pipeline(calibration, method=self.method, radius_mm=c.beam_radius_mm)
        a = c.alignment
        settings = LoopSettings(
            mode=a.mode, hold=a.hold,
            reference=np.array(a.reference) if a.reference else reference_direction(calibration),
            target_mm=np.array(a.target_mm) if a.target_mm else None, limits=c.limits.planner,
            angle_tol_deg=a.angle_tol_deg, offset_tol_mm=a.offset_tol_mm, stable_frames=c.loop.stable_frames,
            max_auto_steps=c.loop.max_auto_steps, actuation_tolerance=c.loop.actuation_tolerance)
        T = {k: (v.R, v.t) for k, v in arm_transforms(c).items()}
        self.loop = ApprovalLoop(self.link, T, settings, self.audit)
        if c.camera.record:
            self.recorder = Recorder(c.camera.record)
        self._thread = threading.Thread(target=self._run, name="station-frames", daemon=True)
        self._thread.start()
        return self

    def _camera(self) -> CameraSource:
        c = self.config.camera
        lit = lambda: frozenset(self.config.projectors.enabled)  # noqa: E731
        if c.source == "sim":
            if self.sim is None:
                raise ValueError("camera.source = \"sim\" needs serial.url = \"sim\"")
            source: CameraSource = self.sim.camera
        elif c.source.startswith("replay:"):
            source = ReplaySource(c.source[len("replay:"):], rate_hz=c.rate_hz)
        else:
            dev = int(c.source) if c.source.isdigit() else c.source
            source = OpenCVCamera(dev, lit, width=c.width, height=c.height, fps=c.rate_hz,
                                  exposure=c.exposure, gain=c.gain)
        if c.background_subtraction:
            names = frozenset(self.config.projectors.enabled)

            def set_projectors(on: frozenset[str]) -> None:
                for name in sorted(names):
                    self.link.set_projector(name, name in on)

            source = BackgroundSubtraction(source, set_projectors, names)
        return source

    def apply_config(self, config: StationConfig, sections: list[str]) -> None:
        """Take a new config; of it, ``alignment``, ``limits`` and ``loop`` apply at once."""
        s = self.loop.settings
        a, lim, lp = config.alignment, config.limits, config.loop
        if "alignment" in sections:
            s.mode, s.hold = a.mode, a.hold
            s.reference = np.array(a.reference) if a.reference else reference_direction(self.calibration)
            s.target_mm = np.array(a.target_mm) if a.target_mm else None
            s.angle_tol_deg, s.offset_tol_mm = a.angle_tol_deg, a.offset_tol_mm
        if "limits" in sections:
            s.limits = lim.planner
        if "loop" in sections:
            s.stable_frames, s.max_auto_steps, s.actuation_tolerance = \
                lp.stable_frames, lp.max_auto_steps, lp.actuation_tolerance
        self.config = config

    def set_method(self, method: str) -> None:
        """Switch the axis method (``fit`` or ``corners``) from the next frame on."""
        self.pipeline = Pipeline(self.calibration, method=method, radius_mm=self.config.beam_radius_mm)
        self.method = method

    def _run(self) -> None:
        times: list[float] = []
        while not self._stop.is_set():
            try:
                frame = self.camera.read()
                self.camera_error = ""
            except (CameraError, LinkError) as exc:
                self.camera_error = str(exc)
                time.sleep(0.2)
                continue
            m = self.pipeline.measure(frame.image, frame.dark)
            js = {"frame_id": frame.id, "timestamp": frame.timestamp, **m.to_json(),
                  "misalignment": measured_misalignment(m)}
            self.loop.on_measurement(frame.id, frame.timestamp, js)
            if self.recorder is not None:
                self.recorder.write(frame, js)
            now = time.monotonic()
            times = [t for t in times if now - t < 2.0] + [now]
            self.frame_rate_hz = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0
            with self.new_frame:
                self.latest = Latest(frame, m, js, time.time())
                self.new_frame.notify_all()

    def stop(self) -> None:
        """Stop the arms' motion, then close the serial line and the camera."""
        self._stop.set()
        if self.link is not None and self.link.connected:
            try:
                self.link.stop()
            except LinkError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.link is not None:
            self.link.close()
        if self.camera is not None:
            self.camera.close()
        if self.recorder is not None:
            self.recorder.close()
        if self.sim is not None:
            self.sim.close()
        if self.audit is not None:
            self.audit.close()

