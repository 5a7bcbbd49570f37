"""Request and response models: the single definition the OpenAPI page documents."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool

from app.config import (AlignmentConfig, CalibrationConfig, CameraConfig, LimitsConfig, LoopConfig, ProjectorsConfig,
                        SerialConfig, SimConfig, ArmConfig)


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ErrorOut(BaseModel):
    """Every refusal: what was wrong, in words a person can act on."""

    detail: str


REFUSALS = {401: "no token, or an unknown one", 403: "the token's role is too low", 404: "no such thing",
            409: "not now: stale, busy, in fault, or not yet possible (the detail says why)",
            413: "a body or file too large", 415: "not an image (or its size unreadable from its header)",
            422: "a bad value, named", 423: "the emergency stop is engaged",
            429: "too many requests from this token", 503: "busy, nothing measured yet, or the audit log cannot be written (a full disk); try again"}


def refusals(*codes: int) -> dict:
    """The OpenAPI ``responses`` of these refusals, each an ``ErrorOut``."""
    return {code: {"model": ErrorOut, "description": REFUSALS[code]} for code in codes}


class Misalignment(BaseModel):
    angle_deg: float
    offset_mm: float


class Averaged(BaseModel):
    """What the loop decides on: the misalignment averaged over its stable frames, its
    standard deviation, and the tolerances it is held to."""

    misalignment: Misalignment
    uncertainty: Misalignment
    tolerance: Misalignment


class CameraExposure(BaseModel):
    saturated_share: float | None  # of the stripes' centre points
    peak_median: float | None  # grey levels above background
    warning: str


class CameraStatus(BaseModel):
    source: str
    connected: bool
    error: str
    rate_hz: float  # the camera's configured rate (frame_rate_hz: what is measured)
    dropped: dict[str, int] = {}  # frames dropped, by why (their lighting was not certain, ...)
    dropped_total: int = 0
    exposure: CameraExposure | None = None
    model_config = ConfigDict(extra="allow")


class SerialStatus(BaseModel):
    url: str
    connected: bool
    alarm: str | None
    reconnects: int
    last_error: str
    corrupt_lines: int


class ArmStatus(BaseModel):
    arm: str
    kind: Literal["cartesian", "joint"]
    mechanism: str
    axes: list[str]
    homed: bool
    position: list[float] | None  # in its own terms (a cartesian arm's pose, a joint arm's axes)


class HomeOut(BaseModel):
    arm: str
    state: Literal["done"]


class ControllerStatus(BaseModel):
    """One controller: what it is, its session and its health."""

    url: str
    kind: Literal["serial", "ur"]
    protocol: int | None  # the protocol version in use (serial controllers)
    boot: str | None  # its boot id (protocol 3; a UR arm: none)
    build: str | None
    connected: bool
    alarm: str | None
    estop_confirmed: bool | None
    heartbeat_ms: int
    reconnects: int
    corrupt_lines: int
    last_error: str
    restart: str | None  # a restart seen and not yet released
    unresponsive: str  # why the controller is taken as not answering (its liveness), or ""
    arms: list[ArmStatus]


class AuditStatus(BaseModel):
    """The audit log: whether its last write succeeded, the events the disk could not hold."""

    path: str
    writing: bool
    lost: int
    error: str


class WhoAmIOut(BaseModel):
    """The token's holder as the audit log names it, and its role: what it may do."""

    name: str
    role: Literal["viewer", "operator", "admin"]


class StatusOut(BaseModel):
    revision: int  # the loop's change counter: a status older than a command's answer is older news
    state: str
    reason: str
    estop: bool
    estop_confirmed: bool | None  # the controller answered the last e-stop (None: none sent)
    auto: bool
    auto_steps: int
    alignment_mode: Literal["hold", "reference"]
    hold: str
    method: Literal["fit", "corners"]
    frame_rate_hz: float
    frame_id: int | None
    frame_age_ms: float | None
    misalignment: Misalignment | None  # the newest frame's
    averaged: Averaged | None  # the loop's
    unsteady: str = ""  # a beam that jumped between frames with no move commanded: nothing is proposed until it holds
    tolerance: Misalignment  # the coaxial tolerances the loop holds the beams to
    calibration_sigma: Misalignment | None  # what the calibration alone leaves uncertain (its file's quality)
    camera: CameraStatus
    serial: SerialStatus  # every controller together
    controllers: list[ControllerStatus]  # each controller
    estop_unconfirmed: list[str]  # the controllers that have not confirmed the last e-stop
    proposal_id: str | None
    audit: AuditStatus
    errors: list[str]


class BeamOut(BaseModel):
    """One beam as ``trussalign measure`` prints it (``found: false`` with a ``reason``)."""

    label: str
    found: bool
    reason: str | None = None
    method: str | None = None
    direction: list[float] | None = None
    axis_points: list[list[float]] | None = None
    radius_mm: float | None = None
    rms_mm: float | None = None
    direction_sigma_deg: float | None = None
    position_sigma_mm: float | None = None
    axis_points_sigma_mm: list[float] | None = None  # the axis' sigma at each of axis_points


class MeasureOut(BaseModel):
    image: str | None
    elapsed_ms: float
    cylinders: list[BeamOut]


class MeasurementOut(BaseModel):
    frame_id: int
    timestamp: float
    elapsed_ms: float
    cylinders: list[BeamOut]
    misalignment: Misalignment | None


class BaseMoveOut(BaseModel):
    frame: str
    rotvec_deg: list[float]
    translation_mm: list[float]
    position_from: list[float] | None = None  # the arm's position before and after, in its own
    position_to: list[float] | None = None  # terms (a cartesian arm's pose, a joint arm's axes)


class StepOut(BaseModel):
    cylinder: str
    kind: Literal["rotate", "translate"]
    axis_point: list[float] | None = None
    axis_direction: list[float] | None = None
    angle_deg: float | None = None
    vector_mm: list[float] | None = None
    move: BaseMoveOut | None = None


class ProposalOut(BaseModel):
    id: str
    frame_id: int
    mode: Literal["hold", "reference"]
    steps: list[StepOut]
    predicted: Misalignment
    measured: Misalignment
    uncertainty: Misalignment
    created: float  # seconds since the epoch
    duration_s: float  # the moves' time at the arms' speeds
    checked: str  # the limits and the workspace the plan was checked against
    fraction: float  # of the whole move that the steps make (below 1 after "a smaller step")


class ApproveOut(BaseModel):
    move_id: str


class ApproveIn(_In):
    """The frame the approval was given on (the page always sends the one it showed): an
    approval given on a view older than ``[loop] max_view_age_s`` is refused (409)."""

    frame_id: int | None = Field(None, ge=0)


class RejectIn(_In):
    """Why (optional, kept in the audit log), and how much of the whole move the proposals
    that follow make until one is approved (1: all of it; 0.5: half the way)."""

    reason: str = Field("", max_length=500)
    fraction: float = Field(1.0, gt=0, le=1)


class RejectOut(BaseModel):
    rejected: str


class MoveOut(BaseModel):
    id: str
    proposal_id: str
    state: Literal["queued", "executing", "done", "failed", "cancelled"]
    steps_total: int
    steps_done: int
    reason: str
    result: dict[str, Any] | None
    duration_s: float  # the moves' time at the arms' speeds
    started_at: float | None  # seconds since the epoch; null until it executes


class EstopOut(BaseModel):
    state: str
    reason: str
    revision: int


class ReleaseOut(BaseModel):
    state: str
    revision: int


class AuditEvent(BaseModel):
    id: int
    ts: float
    kind: str
    proposal_id: str | None
    move_id: str | None
    who: str | None
    detail: dict[str, Any]


class HistoryOut(BaseModel):
    steps: list[dict[str, Any]]
    audit: list[AuditEvent]


class ModeIn(_In):
    auto: StrictBool | None = None
    alignment_mode: Literal["hold", "reference"] | None = None
    hold: str | None = None
    method: Literal["fit", "corners"] | None = None


class ModeOut(BaseModel):
    auto: bool
    alignment_mode: Literal["hold", "reference"]
    hold: str
    method: Literal["fit", "corners"]


class ConfigIn(_In):
    """Sections to replace; each as in the station config file."""

    camera: CameraConfig | None = None
    serial: SerialConfig | None = None
    calibration: CalibrationConfig | None = None
    arms: dict[str, ArmConfig] | None = None
    limits: LimitsConfig | None = None
    alignment: AlignmentConfig | None = None
    loop: LoopConfig | None = None
    projectors: ProjectorsConfig | None = None
    sim: SimConfig | None = None
    data_dir: str | None = None
    beam_radius_mm: float | None = None


class ConfigOut(BaseModel):
    applied: list[str]
    restart_required: list[str]


class ViserOut(BaseModel):
    port: int | None  # viser's own port, on loopback only
    page: str | None  # the 3-D view's page on this server


VIEW_ID = r"[A-Za-z0-9_-]{1,64}"  # a 3-D view's id, as its page gives it to the relay


class PaceIn(_In):
    view: str = Field(pattern=f"^{VIEW_ID}$", description="the id the 3-D view's page gave the relay")
    seconds: float = Field(ge=0.0, le=10.0, description="least time between two updates (0: as they come)")


class ArmCalibrationOut(BaseModel):
    arm: str
    rotvec_deg: list[float]
    translation_mm: list[float]
    rms_deg: float
    rms_mm: float
    moves: int


class CaptureOut(BaseModel):
    id: int
    kind: Literal["camera", "plane", "bar"]
    plane: str | None
    corners: int
    stripe_points: int


class BoardOut(BaseModel):
    cols: int
    rows: int
    square_mm: float


class CoverageOut(BaseModel):
    """Where the captures' target points fell: counts per cell of a grid over the image (rows
    top to bottom), the fraction of cells reached, the zones (of a 3 x 3 split) not reached."""

    grid: list[list[int]]
    cells_covered: float
    empty_zones: list[str]
    map: str


class CalibrationSessionOut(BaseModel):
    board: BoardOut
    captures: list[CaptureOut]
    result: dict[str, Any] | None
    planes: list[str]
    coverage: CoverageOut


class SavedOut(BaseModel):
    path: str


class ClearedOut(BaseModel):
    captures: int
