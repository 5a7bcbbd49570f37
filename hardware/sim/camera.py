"""The simulated station's camera: renders the simulated beams at their current poses,
anew only when the scene changed, with fresh sensor noise in every frame."""

from __future__ import annotations

import time
from typing import Callable

import cv2

from hardware.camera import CameraError, Frame, Pacer
from vision.render import Scene, expose, noise_sigma, render_radiance


class SimCamera:
    """The simulated station's camera.

    Args:
        scene_fn: Returns the current scene (beams at their current poses).
        version_fn: Returns a number that changes whenever the scene does.
        lit_fn: Returns the names of the projectors now on.
        rate_hz: Frames per second.
        seed: Seeds OpenCV's noise generator in the thread that reads the first frame.
        loss: ``(from, until)``, seconds since the epoch: no frame in that window (a camera
            unplugged, a dead driver); ``read`` waits and raises ``CameraError``.
    """

    name = "sim"

    def __init__(self, scene_fn: Callable[[], Scene], version_fn: Callable[[], int],
                 lit_fn: Callable[[], frozenset[str]], *, rate_hz: float = 15.0, seed: int = 0,
                 loss: tuple[float, float] | None = None):
        self._scene_fn = scene_fn
        self._version_fn = version_fn
        self._lit_fn = lit_fn
        self._pacer = Pacer(rate_hz)
        self._seed = seed
        self._key = None
        self._radiance = None
        self._next_id = 1
        self.renders = 0
        self.loss = loss

    def read(self, timeout_s: float = 5.0) -> Frame:
        if self._seed is not None:
            cv2.setRNGSeed(self._seed)
            self._seed = None
        self._pacer.wait()
        if self.loss is not None and self.loss[0] <= time.time() < self.loss[1]:
            time.sleep(min(timeout_s, 0.5))
            raise CameraError(f"{self.name}: no frame from the camera (simulated camera loss)")
        lit = frozenset(self._lit_fn())
        key = (self._version_fn(), lit)
        # The capture time is when the scene was sampled: a render that takes longer than a
        # motion's last moments must not be stamped as if taken after it.
        captured = time.time()
        scene = None
        if key != self._key:
            scene = self._scene_fn()
            self._radiance = render_radiance(scene, lit)
            self._sigma = noise_sigma(self._radiance, scene.sensor)
            self._key, self._sensor = key, scene.sensor
            self.renders += 1
        image = expose(self._radiance, self._sensor, None, self._sigma)
        frame = Frame(self._next_id, captured, lit, image)
        self._next_id += 1
        return frame

    def status(self) -> dict:
        lost = self.loss is not None and self.loss[0] <= time.time() < self.loss[1]
        return {"source": self.name, "connected": not lost, "renders": self.renders}

    def close(self) -> None:
        pass
