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
            if not c.calibration.file:
                raise ValueError("calibration.file: a real station needs its calibration file "
                                 "(trussalign calibrate camera, then planes)")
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

    def busy(self, reason: str, who: str):
        """Hold the approval loop while the station uses the arms or projectors otherwise."""
        return self.loop.suspended(reason, who)

    def fresh_frame(self, after_s: float, timeout_s: float = 15.0) -> Latest:
        """The next measured frame captured after ``after_s`` (seconds since the epoch)."""
        from app.loop import LoopError

        deadline = time.monotonic() + timeout_s
        with self.new_frame:
            while self.latest is None or self.latest.frame.timestamp <= after_s:
                if not self.new_frame.wait(max(0.0, deadline - time.monotonic())):
                    raise LoopError(f"no frame from the camera for {timeout_s:.0f} s ({self.camera_error})", 409)
            return self.latest

    def calibrate_arm(self, label: str, *, who: str, rotation_deg: float = 5.0, translation_mm: float = 20.0,
                      frames: int = 6) -> dict:
        """Find arm ``label``'s base frame in camera coordinates from known moves (hand-eye).

        Rotations about the base's three axes and translations along them, each measured
        before and after (``frames`` frames averaged), then the same moves undone in reverse
        order and a last correction from the controller's readback; the least-squares base
        pose replaces the loop's, and is returned. The move each arm really made is read back
        from the controller's STATUS (its encoders), so its actuation error does not count.

        Raises:
            LoopError: the station is busy, e-stopped or in fault, or a move did not finish.
            CalibrationRefused: the observations do not determine the pose.
        """
        from app.loop import LoopError
        from hardware.link import MoveState
        from vision.calibrate import ArmObservation, solve_hand_eye
        from vision.geometry import rotation_from_rotvec_deg, rotvec_deg_from_rotation, unit

        if label not in self.loop.T_cam_base:
            raise LoopError(f"no arm {label!r}", 404)

        def axis_now(after_s: float) -> tuple[np.ndarray, np.ndarray]:
            got = []
            while len(got) < frames:
                latest = self.fresh_frame(after_s)
                after_s = latest.frame.timestamp
                beam = latest.measurement.beam(label)
                if not beam.found:
                    raise LoopError(f"beam {label} not measured after the move: {beam.reason}", 409)
                got.append((np.mean(beam.axis_points_mm, axis=0), np.asarray(beam.direction)))
            d0 = got[0][1]
            return (np.mean([g[0] for g in got], axis=0),
                    unit(np.mean([g[1] * np.sign(g[1] @ d0) for g in got], axis=0)))

        def pose_now() -> tuple[np.ndarray, np.ndarray]:
            rotvec, trans = self.link.status()["poses"][label]
            return rotation_from_rotvec_deg(rotvec), np.asarray(trans, float)

        def move(rotvec, trans) -> None:
            m = self.link.move(label, rotvec, trans)
            if m.state == MoveState.ACCEPTED:
                self.link.wait(m)
            self.audit.record("command", who=who, arm=label, rotvec_deg=list(rotvec), translation_mm=list(trans),
                              state=m.state.value, reason=m.reason, phase="calibration")
            if m.state != MoveState.DONE:
                raise LoopError(f"calibration move of arm {label}: {m.state.value} {m.reason}", 409)

        plan = [(np.eye(3)[k] * rotation_deg, np.zeros(3)) for k in range(3)] + \
               [(np.zeros(3), np.eye(3)[k] * translation_mm) for k in range(3)]
        observations, done = [], []
        self.audit.record("calibration", who=who, arm=label, phase="start")
        with self.busy(f"calibrating arm {label}", who):
            R_start, t_start = pose_now()
            try:
                before = axis_now(time.time())
                for rotvec, trans in plan:
                    R0, t0 = pose_now()
                    move(rotvec, trans)
                    done.append((rotvec, trans))
                    R1, t1 = pose_now()
                    after = axis_now(time.time())
                    D_R = R1 @ R0.T  # the move made: T1 = D T0
                    observations.append(ArmObservation(D_R, t1 - D_R @ t0, before, after))
                    before = after
            finally:
                for rotvec, trans in reversed(done):  # put the beam back where it was
                    R = rotation_from_rotvec_deg(rotvec)
                    move(rotvec_deg_from_rotation(R.T), -(R.T @ np.asarray(trans, float)))
                if done:  # the arm missed each move a little: one last move from its readback
                    R_now, t_now = pose_now()
                    D_R = R_start @ R_now.T
                    move(rotvec_deg_from_rotation(D_R), t_start - D_R @ t_now)
        result = solve_hand_eye(observations)
        self.loop.T_cam_base[label] = (result.R_cam_base, result.t_cam_base)
        out = {"arm": label, "rotvec_deg": rotvec_deg_from_rotation(result.R_cam_base).tolist(),
               "translation_mm": result.t_cam_base.tolist(), "rms_deg": result.rms_deg, "rms_mm": result.rms_mm,
               "moves": len(observations)}
        self.audit.record("calibration", who=who, phase="done", **out)
        return out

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
            try:
                m = self.pipeline.measure(frame.image, frame.dark)
            except Exception as exc:  # one bad frame must not stop the station; say so, keep the frame thread
                self.camera_error = f"pipeline failed on frame {frame.id}: {exc!r}"
                self.audit.record("pipeline_error", frame_id=frame.id, error=repr(exc))
                continue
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
        """Stop the arms' motion, then close the serial line and the camera (whatever started)."""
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

