"""Request and response models: the single definition the OpenAPI page documents."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel


class StatusOut(BaseModel):
    state: str
    reason: str
    estop: bool
    auto: bool
    alignment_mode: str
    hold: str
    method: str
    frame_rate_hz: float
    frame_id: int | None
    frame_age_ms: float | None
    misalignment: dict[str, float] | None
    camera: dict
    serial: dict
    proposal_id: str | None


class ApproveOut(BaseModel):
    move_id: str


class ModeIn(BaseModel):
    auto: bool | None = None
    alignment: Literal["hold", "reference"] | None = None
    hold: str | None = None
    method: str | None = None
