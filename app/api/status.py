"""The station's status: one function for ``GET /status`` and the stream, assembling what
each component reports of itself (``status()``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from app.api.models import StatusOut

if TYPE_CHECKING:
    from app.api.hub import FrameHub
    from app.station import Station


def status_of(station: "Station", hub: "FrameHub") -> StatusOut:
    """State, reason, e-stop, modes, frame rate and age, misalignment, camera and serial link."""
    frames, audit = station.frames.status(), station.audit.status()
    errors = [e for e in (frames["error"], hub.error, station.scene.status()["error"], audit["error"]) if e]
    return StatusOut(
        **station.loop.status(), **station.controllers.status(), method=station.method,
        frame_rate_hz=frames["frame_rate_hz"], frame_id=frames["frame_id"], misalignment=frames["misalignment"],
        camera={**station.camera.status(), "error": frames["error"], "rate_hz": station.config.camera.rate_hz,
                "exposure": frames["exposure"]},
        audit=audit, errors=errors)
