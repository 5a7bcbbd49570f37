"""The simulated station's cameras: they render the simulated beams at their current poses,
with the projectors' light as it physically was during each exposure.

- ``SimCamera`` exposes when read (a software trigger), fast: a frame is rendered anew only
  when the scene or the light changed, with fresh sensor noise in every frame.
- ``FreeRunningCamera`` behaves as a real camera does: it exposes continuously at its rate
  (or on each pulse of the controller's trigger output) into a queue of buffers and
  delivers the oldest, as V4L2 does; when the queue is full new frames are lost. A frame
  exposed across a projector's switch is partly lit.

``Light`` is the projectors' physical light: each switch takes effect ``latency_s`` after
the controller executed the command.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import replace
from typing import Callable

import cv2
import numpy as np

from hardware.camera import CameraError, Frame, Pacer, ReadBound
from vision.render import Scene, render_radiance
from vision.sensor import expose, noise_sigma


class Light:
    """The projectors' physical light, switching ``latency_s`` after each command.

    Args:
        names: The projectors, all on at first.
        latency_s: How long after the command a projector's light changes.
    """

    def __init__(self, names: tuple[str, ...], latency_s: float = 0.0):
        self.latency_s = latency_s
        self._events: deque[tuple[float, str, bool]] = deque(maxlen=256)  # (monotonic time, name, on)
        self._initial = {n: True for n in names}
        self._lock = threading.Lock()

    def switch(self, name: str, on: bool) -> None:
        with self._lock:
            self._events.append((time.monotonic() + self.latency_s, name, on))

    def at(self, t: float) -> frozenset[str]:
        """The projectors whose light is on at monotonic time ``t``."""
        state = self._state_before(t)
        return frozenset(n for n, on in state.items() if on)

    def _state_before(self, t: float) -> dict[str, bool]:
        with self._lock:
            events = list(self._events)
        state = dict(self._initial)
        for when, name, on in events:
            if when > t:
                break
            state[name] = on
        return state

    def exposure(self, a: float, b: float) -> list[tuple[frozenset[str], float]]:
        """The states the light went through in ``[a, b]``, each with its share of the time."""
        with self._lock:
            events = [e for e in self._events if a < e[0] < b]
        state = self._state_before(a)
        parts: list[tuple[frozenset[str], float]] = []
        t = a
        for when, name, on in events + [(b, "", False)]:
            if when > t:
                parts.append((frozenset(n for n, v in state.items() if v), (when - t) / max(b - a, 1e-9)))
                t = when
            if name:
                state[name] = on
        return parts or [(self.at(a), 1.0)]


class _Renderer:
    """Radiance per (scene version, lit set), one version kept, with its noise's sigma
    (the exposure of a still scene is then its noise alone); fresh noise per frame."""

    def __init__(self, scene_fn: Callable[[], Scene], version_fn: Callable[[], int]):
        self._scene_fn = scene_fn
        self._version_fn = version_fn
        self._version = None
        self._cache: dict[frozenset[str], np.ndarray] = {}
        self._sigma: dict[frozenset[str], np.ndarray] = {}
        self._scene: Scene | None = None
        self.renders = 0
        self._since: float | None = None  # monotonic start of the image in the making
        self._last_s = 0.0  # how long the last image took

    def making_s(self) -> float:
        since = self._since
        return max(self._last_s, time.monotonic() - since) if since is not None else self._last_s

    def image(self, parts: list[tuple[frozenset[str], float]]) -> np.ndarray:
        self._since = time.monotonic()
        try:
            return self._image(parts)
        finally:
            self._last_s, self._since = time.monotonic() - self._since, None

    def _image(self, parts: list[tuple[frozenset[str], float]]) -> np.ndarray:
        version = self._version_fn()
        if version != self._version:
            self._version, self._cache, self._sigma, self._scene = version, {}, {}, self._scene_fn()
        sensor = self._scene.sensor
        for lit, _ in parts:
            if lit not in self._cache:
                self._cache[lit] = render_radiance(self._scene, lit)
                self.renders += 1
        if len(parts) == 1:  # one lit set throughout the exposure: the common case
            lit = parts[0][0]
            if lit not in self._sigma:
                self._sigma[lit] = noise_sigma(self._cache[lit], sensor)
            return expose(self._cache[lit], sensor, None, self._sigma[lit])
        radiance = sum(self._cache[lit] * np.float32(share) for lit, share in parts)
        return expose(radiance, sensor, None, noise_sigma(radiance, sensor))


class SimCamera:
    """The simulated station's fast camera: exposes when read (a software trigger).

    Args:
        scene_fn: Returns the current scene (beams at their current poses).
        version_fn: Returns a number that changes whenever the scene does.
        light: The projectors' light.
        rate_hz: Frames per second.
        seed: Seeds OpenCV's noise generator in the thread that reads the first frame.
        loss: ``(from, until)``, seconds since the epoch: no frame in that window (a camera
            unplugged, a dead driver); ``read`` waits and raises ``CameraError``.
    """

    name = "sim"
    trigger = "software"

    def __init__(self, scene_fn: Callable[[], Scene], version_fn: Callable[[], int], light: Light, *,
                 rate_hz: float = 15.0, seed: int = 0, loss: tuple[float, float] | None = None):
        self._render = _Renderer(scene_fn, version_fn)
        self._light = light
        self._pacer = Pacer(rate_hz)
        self._seed = seed
        self._next_id = 1
        self.loss = loss

    @property
    def renders(self) -> int:
        return self._render.renders

    def making_s(self) -> float:
        return self._render.making_s()

    def read(self, timeout_s: float = 5.0) -> Frame:
        if self._seed is not None:
            cv2.setRNGSeed(self._seed)
            self._seed = None
        self._pacer.wait()
        if self.loss is not None and self.loss[0] <= time.time() < self.loss[1]:
            time.sleep(min(timeout_s, 0.5))
            raise CameraError(f"{self.name}: no frame from the camera (simulated camera loss)")
        # The capture time is when the scene was sampled: a render that takes longer than a
        # motion's last moments must not be stamped as if taken after it.
        captured, t = time.time(), time.monotonic()
        lit = self._light.at(t)
        image = self._render.image([(lit, 1.0)])
        frame = Frame(self._next_id, captured, lit, image, exposed=(t, t), counter=self._next_id,
                      made_s=self._render.making_s())
        self._next_id += 1
        return frame

    def status(self) -> dict:
        lost = self.loss is not None and self.loss[0] <= time.time() < self.loss[1]
        return {"source": self.name, "connected": not lost, "renders": self.renders}

    def close(self) -> None:
        pass


class FreeRunningCamera:
    """A simulated camera that behaves like a real one.

    Args:
        scene_fn, version_fn, light, rate_hz, seed, loss: As ``SimCamera``'s.
        queue: Buffers the driver holds (V4L2: 4); the oldest is read; when all hold
            unread frames, new ones are lost (counted in ``lost``).
        exposure_s: Exposure time (at most one frame period).
        timestamps: Each frame carries its exposure's bounds (a camera timestamp); False:
            none, as a camera without timestamps (the station bounds it from the read time).
        pulses: Returns the controller's trigger output as ``(since, period_s, count_before)``
            (None: off), for ``trigger = "hardware"``: one exposure per pulse, on it.
    """

    name = "sim-free-running"

    def __init__(self, scene_fn: Callable[[], Scene], version_fn: Callable[[], int], light: Light, *,
                 rate_hz: float = 15.0, seed: int = 0, loss: tuple[float, float] | None = None, queue: int = 4,
                 exposure_s: float = 0.01, timestamps: bool = True,
                 pulses: Callable[[], tuple[float, float, int] | None] | None = None):
        self._render = _Renderer(scene_fn, version_fn)
        self._light = light
        self.period_s = 1.0 / rate_hz
        self.exposure_s = min(exposure_s, self.period_s)
        self.queue = queue
        self.timestamps = timestamps
        self.trigger = "hardware" if pulses is not None else "free"
        self._pulses = pulses
        self.loss = loss
        self.lost = 0
        self._seed = seed
        self._frames: deque[Frame] = deque()
        self._ready = threading.Condition()
        self._stop = threading.Event()
        self._counter = 0
        self._slot: tuple[float, int] = (math.nan, 0)  # the last exposure's (since, slot)
        self._bound = ReadBound(queue)
        self._thread = threading.Thread(target=self._run, name="sim-camera", daemon=True)
        self._thread.start()

    @property
    def renders(self) -> int:
        return self._render.renders

    def making_s(self) -> float:
        return self._render.making_s()

    def _next_exposure(self, after: float) -> tuple[float, int | None] | None:
        """The start of the next exposure after ``after`` and its trigger pulse, if any:
        never the slot of the last one again (``since + k * period - since`` may floor to
        k - 1)."""
        if self._pulses is None:
            since, period, before = 0.0, self.period_s, None
        else:
            trig = self._pulses()
            if trig is None:
                return None
            since, period, before = trig
        k = max(1, math.floor((after - since) / period) + 1)
        if self._slot[0] == since:
            k = max(k, self._slot[1] + 1)
        self._slot = (since, k)
        return since + k * period, None if before is None else before + k

    def _run(self) -> None:
        cv2.setRNGSeed(self._seed)
        t = time.monotonic()
        while not self._stop.is_set():
            nxt = self._next_exposure(t)
            if nxt is None:  # the trigger is off: no exposures
                self._stop.wait(0.01)
                t = time.monotonic()
                continue
            start, pulse = nxt
            end = start + self.exposure_s
            self._stop.wait(max(0.0, end - time.monotonic()))
            t = max(start, time.monotonic() - self.period_s)  # a render that fell behind skips slots
            if self.loss is not None and self.loss[0] <= time.time() < self.loss[1]:
                continue
            self._counter += 1
            with self._ready:
                full = len(self._frames) >= self.queue
            if full:  # every buffer holds an unread frame: this one is lost (and never rendered)
                self.lost += 1
                continue
            image = self._render.image(self._light.exposure(start, end))
            captured = time.time() - (time.monotonic() - start)
            frame = Frame(self._counter, captured, frozenset(), image,
                          exposed=(start, end) if self.timestamps else None, trigger=pulse, counter=self._counter,
                          made_s=self._render.making_s())
            with self._ready:
                self._frames.append(frame)
                self._ready.notify_all()

    def read(self, timeout_s: float = 5.0) -> Frame:
        deadline = time.monotonic() + timeout_s
        with self._ready:
            while not self._frames:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    raise CameraError(f"{self.name}: no frame for {timeout_s:.1f} s")
                self._ready.wait(left)
            frame = self._frames.popleft()
        by_reads = self._bound.exposed()
        if frame.exposed is None:  # no timestamp: the read times and the queue bound it
            frame = replace(frame, exposed=by_reads)
        return frame

    def status(self) -> dict:
        lost = self.loss is not None and self.loss[0] <= time.time() < self.loss[1]
        return {"source": self.name, "connected": not lost and self._thread.is_alive(), "renders": self.renders,
                "lost_at_camera": self.lost}

    def close(self) -> None:
        self._stop.set()
        with self._ready:
            self._ready.notify_all()
        self._thread.join(timeout=5)


class StripeTruth:
    """The truth of a frame's lighting, from its pixels alone, for tests and benches of the
    pairing: ``share(image, lit)`` is how much of the stripe light of ``lit`` the frame
    carries (1: all of it; 0: none), against noise-free renders of the still ``scene`` with
    ``lit`` lit and with nothing lit (each rendered once)."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self._off = render_radiance(scene, frozenset()) * 255.0
        self._on: dict[frozenset[str], tuple[np.ndarray, np.ndarray, float]] = {}

    def share(self, image: np.ndarray, lit: frozenset[str]) -> float:
        lit = frozenset(lit)
        if lit not in self._on:
            added = render_radiance(self.scene, lit) * 255.0 - self._off
            mask = added > 20.0
            if not mask.any():
                raise ValueError(f"the scene shows no stripe light of {sorted(lit)}")
            self._on[lit] = (mask, self._off[mask], float(added[mask].sum()))
        mask, off, full = self._on[lit]
        return float((image[mask].astype(np.float32) - off).sum()) / full
