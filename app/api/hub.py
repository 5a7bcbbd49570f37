"""Annotated frames for every viewer: drawn and JPEG-encoded once per frame, in a thread of
their own; each WebSocket client takes the newest (a slow client skips frames, it never
slows the others or the pipeline)."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from dataclasses import dataclass

import cv2

from app.annotate import annotate
from app.station import Latest, Station


@dataclass(frozen=True)
class Published:
    version: int
    jpeg: bytes
    meta: dict  # frame_id, timestamp (capture), measurement JSON, published_at


class FrameHub:
    def __init__(self, station: Station, *, quality: int = 80):
        self.station = station
        self.quality = quality
        self.latest: Published | None = None
        self._version = 0
        self._message: tuple[int, str] | None = None
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._event: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="frame-hub", daemon=True)

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._event = asyncio.Event()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self.station.new_frame:
            self.station.new_frame.notify_all()
        self._thread.join(timeout=2)

    def _run(self) -> None:
        seen = None
        while not self._stop.is_set():
            with self.station.new_frame:
                self.station.new_frame.wait_for(
                    lambda: self._stop.is_set() or (self.station.latest is not None and self.station.latest is not seen), 1.0)
                latest: Latest | None = self.station.latest
            if self._stop.is_set() or latest is None or latest is seen:
                continue
            seen = latest
            try:
                self.publish(latest)
            except Exception as exc:  # one frame that cannot be drawn must not stop the stream; say so
                self.station.camera_error = f"annotating frame {latest.frame.id} failed: {exc!r}"

    def publish(self, latest: Latest) -> Published:
        mis = latest.json.get("misalignment")
        image = annotate(latest.frame.image, latest.measurement, self.station.calibration.camera,
                         misalignment=mis, frame_id=latest.frame.id)
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        self._version += 1
        pub = Published(self._version, buf.tobytes(), {
            "frame_id": latest.frame.id, "timestamp": latest.frame.timestamp, "published_at": time.time(),
            "measurement": latest.json})
        self.latest = pub
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._wake)
        return pub

    def message(self, pub: Published) -> str:
        """The JSON text that goes with a published frame: made once, sent to every client."""
        cached = self._message
        if cached is not None and cached[0] == pub.version:
            return cached[1]
        st = self.station
        proposal = st.loop.current_proposal()
        meta = {"type": "frame", **pub.meta, "sent_at": time.time(), "status": {
            **st.loop.status(), "method": st.method, "frame_rate_hz": round(st.frame_rate_hz, 2),
            "camera": {**st.camera.status(), "error": st.camera_error},
            "serial": {"connected": st.link.connected, "alarm": st.link.alarm, "last_error": st.link.last_error}},
            "proposal": proposal.to_json() if proposal else None,
            "history": st.loop.history[-50:],
            "moves": [m.to_json() for m in list(st.loop.moves.values())[-5:]]}
        text = json.dumps(meta, default=float)
        self._message = (pub.version, text)
        return text

    def _wake(self) -> None:
        event, self._event = self._event, asyncio.Event()
        event.set()

    async def next(self, after_version: int) -> Published:
        """The newest published frame newer than ``after_version``."""
        while self.latest is None or self.latest.version <= after_version:
            await self._event.wait()
        return self.latest
