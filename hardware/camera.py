"""Camera sources behind one interface, and recording.

Every source's ``read()`` blocks until the next ``Frame``: a monotonically increasing
id, the capture time, the image, and the evidence of when it was exposed (the bounds of
its exposure on the monotonic clock, the trigger pulse, the camera's frame counter), from
which ``hardware.lighting`` labels what was lit and pairs lit and dark frames. Sources:

- ``OpenCVCamera``: ``cv2.VideoCapture`` on a device index, ``/dev/video*``, a stream URL
  or a video file; reconnects with back-off when the device vanishes.
- ``ReplaySource``: a folder or glob of images (``name.png`` with ``name.dark.png``), or a
  recording (a folder with ``index.jsonl``), looping or once, at a given rate.
- ``hardware.genicam``: industrial GenICam cameras through pypylon and harvesters.

``Recorder`` writes any source's frames (PNG) and an index with their measurements (JSON Lines).
"""

from __future__ import annotations

import glob
import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from vision.images import ImageError, load_image, to_grey



@dataclass(frozen=True)
class Frame:
    """One captured frame.

    Attributes:
        id: Increases by one per frame of a source.
        timestamp: Capture time, seconds since the epoch.
        lit: Names of the projectors that were on.
        image: (H, W) uint8 grey image.
        dark: (H, W) uint8 image with the projectors off, when paired.
        exposed: ``(from, until)``, monotonic seconds: the whole exposure lay within
            these (the source's evidence: a camera timestamp, a software trigger, or the
            read time less what the camera's queue can hold); None: unknown.
        trigger: The controller's trigger pulse it was exposed on (hardware trigger).
        counter: The camera's own frame counter, where it has one (gaps: frames lost).
        made_s: How long the camera itself took to make it after its exposure (a simulated
            camera's render; 0 for a real camera): the frame is that much older on arrival.
    """

    id: int
    timestamp: float
    lit: frozenset[str]
    image: np.ndarray
    dark: np.ndarray | None = None
    exposed: tuple[float, float] | None = None
    trigger: int | None = None
    counter: int | None = None
    made_s: float = 0.0


class CameraError(RuntimeError):
    """A source that cannot deliver frames (with the reason)."""


class CameraSource(Protocol):
    name: str
    trigger: str  # "free" (exposes on its own), "software" (when read) or "hardware"

    def read(self, timeout_s: float = 5.0) -> Frame: ...

    def making_s(self) -> float:
        """How long the camera itself takes to make a frame: a simulated camera's render (the
        one in progress, or else the last), which a loaded machine makes slow; 0 for a real
        camera, whose frames arrive or do not. The frame watchdog allows for it."""
        ...

    def status(self) -> dict: ...

    def close(self) -> None: ...


class Pacer:
    """Releases frames at a fixed rate."""

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.next = time.monotonic()

    def wait(self) -> None:
        now = time.monotonic()
        if self.next > now:
            time.sleep(self.next - now)
        self.next = max(self.next + self.period, time.monotonic() - self.period)


class ReadBound:
    """Bounds a frame's exposure from the read times alone, for a camera without timestamps.

    A driver holds at most ``queue`` frames and exposes one more: when a read returns, at
    most ``queue`` frames exist that are not read yet, so the frame read ``queue + 1`` reads
    later began its exposure after that return, however long the reader paused.
    """

    def __init__(self, queue: int):
        self._returns: deque[float] = deque([-math.inf] * (queue + 1), maxlen=queue + 1)

    def exposed(self) -> tuple[float, float]:
        """The bounds of the frame just read (call once per frame, when its read returns)."""
        now = time.monotonic()
        bound = (self._returns[0], now)
        self._returns.append(now)
        return bound


class OpenCVCamera:
    """``cv2.VideoCapture`` with reconnection.

    A free-running camera: a frame's exposure is bounded by its buffer timestamp where it
    is on the monotonic clock (V4L2's, ``CAP_PROP_POS_MSEC``), else by the read times and
    the driver's queue (``ReadBound``; V4L2 keeps four buffers).

    Args:
        source: Device index, ``/dev/video*`` path, stream URL or video file.
        width, height, fps: Passed to the backend where it allows.
        exposure_us: Exposure time; to V4L2 in its unit (100 us), where the backend allows.
        gain_db: Passed as the backend's gain where it allows.
        queue: Frames the camera's driver buffers (V4L2: 4).
        reconnect_max_s: Longest back-off between reconnection attempts.
        channel: ``grey``, or the lasers' colour channel of a colour camera (``to_grey``).
    """

    trigger = "free"

    def __init__(self, source: int | str, *, width: int | None = None, height: int | None = None,
                 fps: float | None = None, exposure_us: float | None = None, gain_db: float | None = None,
                 queue: int = 4, reconnect_max_s: float = 5.0, channel: str = "grey"):
        self.name = f"opencv:{source}"
        self.channel = channel
        self._source = source
        self._period_s = 1.0 / fps if fps else 0.2
        self._exposure_s = (exposure_us or 0.0) * 1e-6 or self._period_s
        self._queue = queue
        self._props = {cv2.CAP_PROP_FRAME_WIDTH: width, cv2.CAP_PROP_FRAME_HEIGHT: height, cv2.CAP_PROP_FPS: fps,
                       cv2.CAP_PROP_EXPOSURE: None if exposure_us is None else exposure_us / 100.0,
                       cv2.CAP_PROP_GAIN: gain_db}
        self._reconnect_max_s = reconnect_max_s
        self._cap: cv2.VideoCapture | None = None
        self._next_id = 1
        self.reconnects = 0
        self.connected = False
        self.error = ""
        self._open()

    def _open(self) -> bool:
        cap = cv2.VideoCapture(self._source)
        if not cap.isOpened():
            self.connected, self.error = False, f"cannot open {self._source!r}"
            return False
        for prop, value in self._props.items():
            if value is not None:
                cap.set(prop, value)  # backends ignore what they do not support
        self._cap, self.connected, self.error = cap, True, ""
        self._bound = ReadBound(self._queue)
        return True

    def read(self, timeout_s: float = 5.0) -> Frame:
        deadline = time.monotonic() + timeout_s
        backoff = 0.05
        while True:
            if self._cap is not None:
                ok, img = self._cap.read()
                if ok and img is not None:
                    try:
                        img = to_grey(img, self.channel, name=str(self._source))
                    except ImageError as exc:
                        raise CameraError(str(exc)) from None
                    frame = Frame(self._next_id, time.time(), frozenset(), img, exposed=self._exposed())
                    self._next_id += 1
                    return frame
                self._cap.release()
                self._cap = None
                self.connected, self.error = False, f"{self._source!r} stopped delivering frames; reconnecting"
            if time.monotonic() + backoff > deadline:
                raise CameraError(self.error or f"no frame from {self._source!r}")
            time.sleep(backoff)
            backoff = min(2 * backoff, self._reconnect_max_s)
            if self._open():
                self.reconnects += 1

    def _exposed(self) -> tuple[float, float]:
        now = time.monotonic()
        stamp = self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if self._cap is not None else 0.0
        by_reads = self._bound.exposed()
        if now - 2.0 < stamp <= now:  # a buffer timestamp on the monotonic clock (V4L2)
            return stamp - self._exposure_s - self._period_s, stamp + self._period_s
        return by_reads

    def making_s(self) -> float:
        return 0.0  # a device: its frames arrive or do not

    def status(self) -> dict:
        return {"source": self.name, "connected": self.connected, "reconnects": self.reconnects, "error": self.error}

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class ReplaySource:
    """Images from disk, as frames.

    Args:
        pattern: A recording folder (with ``index.jsonl``), a folder of images, or a glob.
            Outside recordings, ``name.dark.png`` beside ``name.png`` is its dark frame.
        loop: Start again after the last frame (else ``read`` raises ``CameraError``).
        rate_hz: Frames per second (0: as fast as read).
        channel: ``grey``, or the lasers' colour channel of colour images (``to_grey``).
    """

    trigger = "software"  # a recorded frame is delivered when read, its lighting as recorded

    def __init__(self, pattern: str | Path, *, loop: bool = True, rate_hz: float = 0.0, channel: str = "grey"):
        self.channel = channel
        self.name = f"replay:{pattern}"
        path = Path(pattern)
        index = path / "index.jsonl"
        self.entries: list[dict] = []
        if index.is_file():
            for n, line in enumerate(index.read_text().splitlines(), 1):
                try:
                    e = json.loads(line)
                    self.entries.append({"image": path / e["image"], "dark": path / e["dark"] if e.get("dark") else None,
                                         "lit": frozenset(e.get("lit", ())), "id": int(e["id"]),
                                         "timestamp": float(e["timestamp"]), "measurement": e.get("measurement")})
                except (ValueError, KeyError, TypeError) as exc:
                    raise CameraError(f"{index}: line {n}: {exc}") from exc
        else:
            files = sorted(glob.glob(str(path / "*"))) if path.is_dir() else sorted(glob.glob(str(pattern)))
            images = [f for f in files if f.lower().endswith((".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"))
                      and ".dark." not in Path(f).name]
            for f in images:
                p = Path(f)
                dark = p.with_name(p.stem + ".dark" + p.suffix)
                self.entries.append({"image": p, "dark": dark if dark.exists() else None, "lit": frozenset(),
                                     "id": None, "timestamp": None, "measurement": None})
        if not self.entries:
            raise CameraError(f"{pattern}: no images found")
        self._loop = loop
        self._pacer = Pacer(rate_hz)
        self._i = 0
        self._next_id = 1

    def read(self, timeout_s: float = 5.0) -> Frame:
        if self._i >= len(self.entries):
            if not self._loop:
                raise CameraError(f"{self.name}: end of replay")
            self._i = 0
        self._pacer.wait()
        e = self.entries[self._i]
        self._i += 1
        try:
            image = load_image(e["image"], channel=self.channel)
            dark = load_image(e["dark"], channel=self.channel) if e["dark"] else None
        except ImageError as exc:
            raise CameraError(str(exc)) from None
        frame = Frame(e["id"] if e["id"] is not None else self._next_id,
                      e["timestamp"] if e["timestamp"] is not None else time.time(), e["lit"], image, dark)
        self._next_id += 1
        return frame

    def making_s(self) -> float:
        return 0.0  # a device: its frames arrive or do not

    def status(self) -> dict:
        return {"source": self.name, "connected": True, "position": self._i, "frames": len(self.entries)}

    def close(self) -> None:
        pass


class Recorder:
    """Writes frames as PNG and an ``index.jsonl`` line per frame, with its measurement."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        (self.folder / "frames").mkdir(parents=True, exist_ok=True)
        self._index = open(self.folder / "index.jsonl", "a")
        self._lock = threading.Lock()

    def write(self, frame: Frame, measurement: dict | None = None) -> None:
        name = f"frames/{frame.id:07d}.png"
        cv2.imwrite(str(self.folder / name), frame.image)
        entry = {"id": frame.id, "timestamp": frame.timestamp, "lit": sorted(frame.lit), "image": name,
                 "dark": None, "exposed": frame.exposed, "trigger": frame.trigger, "counter": frame.counter,
                 "measurement": measurement}
        if frame.dark is not None:
            entry["dark"] = f"frames/{frame.id:07d}.dark.png"
            cv2.imwrite(str(self.folder / entry["dark"]), frame.dark)
        with self._lock:
            self._index.write(json.dumps(entry) + "\n")
            self._index.flush()

    def close(self) -> None:
        self._index.close()
