"""The frame pipeline: camera -> measurement -> axes -> misalignment, once per frame, in a
thread of its own; each measured frame is handed, typed, to every subscriber (the approval
loop, the recorder, the stream, the 3-D scene).

    frame -> stripes -> points -> axes -> misalignment -> subscribers
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Callable

from hardware.camera import CameraError, CameraSource, Frame
from hardware.line import LinkError
from vision.geometry import Axis
from vision.measure import Pipeline
from vision.results import Measurement
from vision.planner import misalignment
from vision.stripes import exposure_of

log = logging.getLogger("trussalign")
FAILING_FRAMES = 10  # a step that fails on this many frames in a row faults the station


class NoFrame(RuntimeError):
    """No measured frame arrived in time (the camera's last error says why)."""


@dataclass(frozen=True)
class MeasuredFrame:
    """One frame, measured: what every consumer of a frame reads, computed once.

    Attributes:
        frame_id: The camera's frame id.
        timestamp: Capture time, seconds since the epoch.
        axes: The found beams' axes by label (camera frame), with their sigmas.
        missing: The beams not found, by label, with the reason.
        misalignment: ``angle_deg`` and ``offset_mm`` between the two beams, or None
            unless exactly two beams exist and both were found.
        frame: The captured frame (None in tests of the loop alone).
        measurement: The pipeline's full result (stripes, fits), when measured from a frame.
        measured_at: When the measurement finished, seconds since the epoch.
        captured: Capture time on the host's monotonic clock (its exposure's end; where the
            source bounds none, when it was read); NaN: unknown (the loop takes its arrival).
            Every age and hold-off is reckoned on it, never on the wall clock.
    """

    frame_id: int
    timestamp: float
    axes: dict[str, Axis]
    missing: dict[str, str] = field(default_factory=dict)
    misalignment: dict[str, float] | None = None
    frame: Frame | None = None
    measurement: Measurement | None = None
    measured_at: float = 0.0
    captured: float = math.nan

    @staticmethod
    def of(frame: Frame, measurement: Measurement) -> "MeasuredFrame":
        axes = measurement.axes()
        missing = {b.label: b.reason or "not found" for b in measurement.beams if not b.found}
        mis = None
        if len(axes) == 2 and not missing:
            a, b = axes.values()
            mis = misalignment(a, b)
        end = frame.exposed[1] if frame.exposed is not None else math.nan
        captured = end if math.isfinite(end) else time.monotonic()
        return MeasuredFrame(frame.id, frame.timestamp, axes, missing, mis, frame, measurement, time.time(), captured)

    @cached_property
    def exposure(self) -> dict | None:
        """How well its stripes are exposed (``vision.stripes.exposure_of``), or None."""
        if self.frame is None or self.measurement is None:
            return None
        refused = any(not beam.found for beam in self.measurement.beams)
        return exposure_of(self.frame.image, self.measurement.stripes, refused=refused)

    @cached_property
    def json(self) -> dict[str, Any]:
        """The edge's view (REST, stream, recorder): ``frame_id``, ``timestamp``, the
        measurement as ``trussalign measure`` prints it, and ``misalignment``."""
        body = self.measurement.to_json() if self.measurement is not None else {}
        return {"frame_id": self.frame_id, "timestamp": self.timestamp, **body, "misalignment": self.misalignment}


Subscriber = Callable[[MeasuredFrame], None]


class FramePipeline:
    """The component that reads the camera and measures every frame.

    Args:
        camera: The frame source.
        pipeline: The measurement, for the station's calibration, method and radius.
        on_error: Called with a description when a frame cannot be read or measured, or a
            subscriber fails (the station records it).
    """

    name = "pipeline"

    def __init__(self, camera: CameraSource, pipeline: Pipeline, *, on_error: Callable[[str], None]):
        self.camera = camera
        self.pipeline = pipeline
        self.latest: MeasuredFrame | None = None
        self.error = ""
        self.failing = ""  # a step failing on every frame (the watchdog faults on it), or ""
        self._failures: dict[str, int] = {}  # failures in a row, by step (the pipeline, each subscriber)
        self._times: list[float] = []  # monotonic times of the frames of the last 2 s
        self._captured: deque[tuple[int, float]] = deque(maxlen=512)  # (frame id, captured): the last ~30 s
        self._on_error = on_error
        self._subscribers: list[Subscriber] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.new_frame = threading.Condition()

    @property
    def frame_rate_hz(self) -> float:
        """Frames measured per second over the last 2 s, as of now (0 when none came)."""
        now = time.monotonic()
        times = [t for t in self._times if now - t < 2.0]
        return len(times) / 2.0 if len(times) > 1 else 0.0

    @property
    def alive(self) -> bool:
        """Whether the frame thread runs (it ends only when stopped, or with ``error`` set)."""
        return self._thread is not None and self._thread.is_alive()

    def age_of(self, frame_id: int) -> float | None:
        """How long ago frame ``frame_id`` was captured (s, monotonic), or None when it is not
        one of the last frames measured (never measured, or long gone)."""
        for seen, captured in reversed(self._captured):
            if seen == frame_id:
                return time.monotonic() - captured
        return None

    def subscribe(self, callback: Subscriber) -> None:
        """Call ``callback`` with every measured frame, on the frame thread (keep it short)."""
        self._subscribers = [*self._subscribers, callback]  # the frame thread reads the old list or the new

    def unsubscribe(self, callback: Subscriber) -> None:
        self._subscribers = [s for s in self._subscribers if s is not callback]

    def status(self) -> dict:
        """Its part of ``/status``: the rate, the newest frame (id, misalignment, exposure) and
        the last error."""
        latest = self.latest
        return {"frame_rate_hz": round(self.frame_rate_hz, 2), "frame_id": latest.frame_id if latest else None,
                "misalignment": latest.misalignment if latest else None,
                "exposure": latest.exposure if latest else None, "error": self.error}

    def set_pipeline(self, pipeline: Pipeline) -> None:
        """Measure with ``pipeline`` from the next frame on (the method switch)."""
        self.pipeline = pipeline

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="station-frames", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self.new_frame:
            self.new_frame.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5)
            if self._thread.is_alive():
                raise RuntimeError("the frame thread did not end within 5 s")

    def fresh(self, after_s: float, timeout_s: float = 15.0, *, lit: frozenset[str] | None = None) -> MeasuredFrame:
        """The next measured frame captured after ``after_s`` (``time.monotonic()``),
        with exactly ``lit`` lit when given.

        Raises:
            NoFrame: none within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s

        def waiting() -> bool:
            m = self.latest
            return m is None or not m.captured > after_s or (lit is not None and m.frame is not None and m.frame.lit != lit)

        with self.new_frame:
            while waiting():
                if self._stop.is_set() or not self.new_frame.wait(max(0.0, deadline - time.monotonic())):
                    raise NoFrame(f"no frame from the camera for {timeout_s:.0f} s ({self.error or 'no error'})")
            return self.latest

    def _run(self) -> None:
        try:
            self._frames()
        except BaseException as exc:  # never a silent dead thread: the watchdog sees it and faults
            self.error = f"the frame thread ended: {exc!r}"
            log.exception("the frame thread ended")
            self._on_error(self.error)

    def _failed(self, who: str, error: str) -> None:
        """A step of a frame's path failed: said at once; recorded (and logged) once per run
        of failures, not per frame; after ``FAILING_FRAMES`` in a row, ``failing`` (a fault)."""
        self.error = error
        n = self._failures.get(who, 0) + 1
        self._failures[who] = n
        if n == 1:
            log.error("%s", error)
            self._on_error(error)
        if n >= FAILING_FRAMES:
            self.failing = f"{error} ({n} frames in a row)"

    def _passed(self, who: str) -> None:
        if self._failures.pop(who, 0) and not self._failures:
            self.failing = ""

    def _frames(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.camera.read()
                self.error = ""
            except (CameraError, LinkError) as exc:
                self.error = str(exc)
                time.sleep(0.2)
                continue
            try:
                measured = MeasuredFrame.of(frame, self.pipeline.measure(frame.image, frame.dark))
                self._passed("pipeline")
            except Exception as exc:  # one bad frame must not stop the station; say so, keep the frame thread
                self._failed("pipeline", f"pipeline failed on frame {frame.id}: {exc!r}")
                continue
            for callback in self._subscribers:
                name = getattr(callback, "__qualname__", repr(callback))
                try:
                    callback(measured)
                    self._passed(name)
                except Exception as exc:  # a consumer's failure is shown, and the others still get the frame
                    self._failed(name, f"{name} failed on frame {frame.id}: {exc!r}")
            now = time.monotonic()
            self._times = [t for t in self._times if now - t < 2.0] + [now]
            self._captured.append((measured.frame_id, measured.captured if math.isfinite(measured.captured) else now))
            with self.new_frame:
                self.latest = measured
                self.new_frame.notify_all()
