"""Annotated frames for every viewer: drawn and JPEG-encoded once per frame, in a thread of
their own; each WebSocket client takes the newest (a slow client skips frames, it never
slows the others or the pipeline)."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from dataclasses import dataclass
from typing import Callable

import cv2

from app.annotate import annotate
from app.api.models import StatusOut
from app.frames import FramePipeline, MeasuredFrame
from app.loop import ApprovalLoop
from vision.calibration import Camera


@dataclass(frozen=True)
class Published:
    version: int
    jpeg: bytes
    meta: dict  # frame_id, timestamp (capture), measurement JSON, published_at


class FrameHub:
    """The stream's component: takes each measured frame, draws and encodes it on its own
    thread, and wakes the WebSocket clients (on the event loop ``bind`` gave it). With no
    stream client watching, nothing is drawn until someone asks (``current``): an unwatched
    station does not spend a third of a core on JPEGs nobody sees.

    Args:
        frames: The frames it draws (it subscribes while started).
        loop: The plan drawn into them, and the stream's proposal, history and moves.
        camera: The calibrated camera (what the drawing projects through).
        status: The station's status, sent with every frame.
    """

    name = "hub"

    def __init__(self, *, frames: FramePipeline, loop: ApprovalLoop, camera: Camera, status: Callable[[], StatusOut],
                 quality: int = 80):
        self.frames, self.loop, self.camera, self.status = frames, loop, camera, status
        self.quality = quality
        self.latest: Published | None = None
        self.error = ""
        self._version = 0
        self._message: tuple[tuple[int, int], str] | None = None
        self._stop = threading.Event()
        self._pending: MeasuredFrame | None = None
        self._unpublished: MeasuredFrame | None = None  # the newest frame, not drawn (nobody watched)
        self._publishing = threading.Lock()
        self._png: tuple[int, bytes] | None = None  # the newest frame's PNG, by frame id
        self.watchers = 0  # stream clients connected (the stream route counts them)
        self._cond = threading.Condition()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._event: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="frame-hub", daemon=True)

    def on_frame(self, measured: MeasuredFrame) -> None:
        with self._cond:
            self._pending = measured
            self._cond.notify()

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Wake clients on ``loop`` (the server's event loop) from now on."""
        self._event = asyncio.Event()
        self._loop = loop

    def start(self) -> None:
        self._thread.start()
        self.frames.subscribe(self.on_frame)

    def stop(self) -> None:
        self.frames.unsubscribe(self.on_frame)
        self._stop.set()
        with self._cond:
            self._cond.notify()
        self._thread.join(timeout=2)
        if self._thread.is_alive():
            raise RuntimeError("the stream's thread did not end within 2 s")

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self._stop.is_set() or self._pending is not None, 1.0)
                measured, self._pending = self._pending, None
            if self._stop.is_set() or measured is None:
                continue
            if not self.watchers:
                self._unpublished = measured
                continue
            self._publish(measured)

    def current(self) -> Published | None:
        """The newest frame drawn, drawing it now if no stream client made it."""
        waiting = self._unpublished
        if waiting is not None:
            self._publish(waiting)
        return self.latest

    def png(self, measured: MeasuredFrame) -> bytes:
        """The frame as the camera gave it, lossless: encoded once per frame, however many
        clients ask (a PNG of 1280x1024 takes tens of milliseconds)."""
        with self._publishing:
            cached = self._png
            if cached is not None and cached[0] == measured.frame_id:
                return cached[1]
        ok, data = cv2.imencode(".png", measured.frame.image)
        png = data.tobytes()
        with self._publishing:
            self._png = (measured.frame_id, png)
        return png

    def _publish(self, measured: MeasuredFrame) -> None:
        try:
            self.publish(measured)
            self.error = ""
        except Exception as exc:  # one frame that cannot be drawn must not stop the stream; say so
            self.error = f"annotating frame {measured.frame_id} failed: {exc!r}"

    def publish(self, measured: MeasuredFrame) -> Published:
        with self._publishing:
            latest = self.latest
            if latest is not None and latest.meta["frame_id"] >= measured.frame_id:
                return latest  # drawn already (by a client's request meanwhile)
            image = annotate(measured.frame.image, measured.measurement, self.camera,
                             misalignment=measured.misalignment, frame_id=measured.frame_id, plan=self.loop.preview())
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            self._version += 1
            pub = Published(self._version, buf.tobytes(), {
                "frame_id": measured.frame_id, "timestamp": measured.timestamp, "published_at": time.time(),
                "measurement": measured.json})
            self.latest = pub
            if self._unpublished is measured:
                self._unpublished = None
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._wake)
        return pub

    def message(self, pub: Published) -> str:
        """The JSON text that goes with a published frame, with the station's status as it is
        when sent: made once per frame and per change of the loop, sent to every client."""
        loop = self.loop
        key = (pub.version, loop.revision)
        cached = self._message
        if cached is not None and cached[0] == key:
            return cached[1]
        proposal = loop.current_proposal()
        meta = {"type": "frame", **pub.meta, "sent_at": time.time(), "status": self.status().model_dump(),
                "proposal": proposal.to_json() if proposal else None,
                "history": loop.history[-50:],
                "moves": [m.to_json() for m in list(loop.moves.values())[-5:]]}
        text = json.dumps(meta, default=float)
        self._message = (key, text)
        return text

    def _wake(self) -> None:
        event, self._event = self._event, asyncio.Event()
        event.set()

    async def next(self, after_version: int) -> Published:
        """The newest published frame newer than ``after_version``."""
        while self.latest is None or self.latest.version <= after_version:
            await self._event.wait()
        return self.latest
