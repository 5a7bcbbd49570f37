"""The station's status: one function for ``GET /status`` and the stream."""

from __future__ import annotations

from typing import TYPE_CHECKING

from app.api.models import StatusOut

if TYPE_CHECKING:
    from app.station import Station


def status_of(station: "Station") -> StatusOut:
    """State, reason, e-stop, modes, frame rate and age, misalignment, camera and serial link."""
    loop, link, frames = station.loop, station.controllers, station.frames
    each = link.describe()
    latest = frames.latest
    proposal = loop.current_proposal()
    audit = station.audit.status()
    errors = [e for e in (frames.error, station.hub.error, getattr(station.scene, "error", ""), audit["error"]) if e]
    return StatusOut(
        revision=loop.revision, state=loop.state.value, reason=loop.reason, estop=loop.state.value == "estopped",
        estop_confirmed=link.estop_confirmed, auto=loop.auto,
        auto_steps=loop.auto_steps, alignment_mode=loop.settings.alignment.mode, hold=loop.settings.alignment.hold,
        method=station.method, frame_rate_hz=round(frames.frame_rate_hz, 2),
        frame_id=latest.frame_id if latest else None,
        frame_age_ms=round(loop.frame_age_s * 1000, 1) if loop.frame_age_s is not None else None,
        misalignment=latest.misalignment if latest else None, averaged=loop.averaged,
        tolerance=loop.settings.alignment.tolerance.to_json(),
        calibration_sigma=loop.settings.calibration_sigma,
        camera={**station.camera.status(), "error": frames.error, "rate_hz": station.config.camera.rate_hz,
                "exposure": latest.exposure if latest else None},
        serial={"url": ", ".join(c["url"] for c in each), "connected": link.connected, "alarm": link.alarm,
                "reconnects": sum(c["reconnects"] for c in each),
                "last_error": "; ".join(c["last_error"] for c in each if c["last_error"]),
                "corrupt_lines": sum(c["corrupt_lines"] for c in each)},
        controllers=each, estop_unconfirmed=link.unconfirmed(),
        proposal_id=proposal.id if proposal else None, audit=audit, errors=errors)
