"""The station config: one TOML file, every key with a default that gives the simulated station.

```toml
data_dir = "data"         # the audit log (audit.sqlite3) lives here
beam_radius_mm = 25.0     # the beams' radius, held fixed by the fit

[camera]
source = "sim"            # "sim"; a device index ("0"); "/dev/video0"; a stream URL; a video
                          # file; "replay:<folder or glob>"; "pylon://SERIAL" (a Basler
                          # camera, pip install -e '.[pylon]'; "pylon://": the first); or
                          # "genicam://SERIAL" (any GenTL producer's, pip install -e
                          # '.[genicam]', with producer = "<path of its .cti>")
channel = "grey"          # or "red", "green", "blue": a colour camera's channel of the lasers
rate_hz = 15.0
background_subtraction = "auto"  # true: alternate lit and dark frames, measure with the dark
                          # one (in room light, and on dirty or textured beams, whose albedo
                          # the dark frame shows and the measurement divides out); "auto":
                          # only while a beam needs them and the room has light; false: never
record = ""               # folder to record every frame and its measurement to
# trigger = "software"    # "free": the camera exposes on its own (OpenCV's way);
                          #   "software": when the station asks (GenICam's and the simulated
                          #   camera's default); "hardware": on the controller's trigger
                          #   output (TRIG, every 1/rate_hz), frames paired by its pulses
queue = 4                 # frames the camera's driver buffers (V4L2: 4)
# exposure_us, gain_db, width, height: set on the camera (OpenCV: where the backend allows)
# pixel_format = "Mono8"  # or "Mono12" (GenICam; scaled to 8 bits, see docs/cameras.md)
# offset_x, offset_y      # the region of interest's corner (GenICam), with width, height
# producer = ""           # genicam://: the GenTL producer (.cti) to load
# features = {}           # GenICam: further features by name, set last, e.g. pylon's
                          #   emulation {ImageFilename = "<folder>", ImageFileMode = "On"}

[serial]
url = "sim://"            # the controller of both arms: any pyserial URL ("/dev/ttyACM0",
                          # "socket://host:port"); "sim://" starts the simulated station
                          # ([sim]) and opens its controller. [arms.L] controller overrides it
reply_timeout_s = 0.5
retries = 3
heartbeat_ms = 250        # the dead-man period asked of a protocol 3 controller: it halts the
                          # arms when the host is silent this long while they move (0: none)

[calibration]
file = ""                 # "": the simulated station's own calibration

[arms.L]                  # the pose of arm L's base in the camera frame (hand-eye:
rotvec_deg = [90.0, 0.0, 0.0]               #   trussalign calibrate arms); without it, the
translation_mm = [-520.0, 300.0, 520.0]     #   simulated arm's true pose, and on a real
                                            #   station no move of that arm is approved
controller = ""           # this arm's own controller: a pyserial URL, "sim://NAME" (a
                          #   simulated controller of its own), or "ur://HOST" (a Universal
                          #   Robots e-Series arm, pip install -e '.[ur]'); "": [serial] url

[limits]
max_step_deg = 5.0        # larger steps are split
max_step_mm = 20.0
workspace_min_mm = [-900.0, -500.0, 150.0]   # box (camera frame) a beam's middle stays in (and the
                                             #   measurement's beam region: a cylinder elsewhere
                                             #   is not a beam)
workspace_max_mm = [900.0, 500.0, 1500.0]

[alignment]
mode = "hold"             # "hold": one beam stays, the other moves onto it; "reference":
hold = "K"                #   the 1988 procedure, both beams onto the reference direction
# reference = [1, 0, 0]   # default: the light planes' common normal
# target_mm = [0, 0, 520] # a point of the alignment line; default: halfway between the beams
angle_tol_deg = 0.05      # coaxial when both are below these
offset_tol_mm = 0.1

[loop]
stable_frames = 10        # frames averaged before a proposal
max_auto_steps = 10       # auto mode stops after this many steps
actuation_tolerance = 0.08
max_frame_age_s = 1.5     # a frame older than this (camera lost, pipeline stuck): fault
verify_timeout_s = 10.0   # no verifying frames this long after a move: fault

[projectors]
enabled = ["L1", "L2", "K1", "K2"]
latency_ms = 30.0         # the longest a projector takes to light or go dark after its
                          #   controller confirmed: frames exposed meanwhile are dropped;
                          #   with background subtraction the first pairs measure it, and
                          #   the longer of the two is used (/status camera.projector_latency)

[auth]                    # bearer tokens, 16 printable ASCII characters or more;
viewer_token = ""         #   TRUSSALIGN_{VIEWER,OPERATOR,ADMIN}_TOKEN override these; without
operator_token = ""       #   any operator token one is generated and printed
admin_token = ""
tokens = [                # named tokens: the audit log says who approved
  # {name = "ana", role = "operator", token = "..."},
]

[sim]
seed = 0
wall = false
start_tilt_deg = 5.0      # each beam starts tilted up to this much and shifted up to this
start_shift_mm = 10.0     #   much on each axis across it (seeded)
speed_mm_s = 20.0
speed_deg_s = 5.0
actuation_error = 0.02
arm_kind = "cartesian"    # or "joint": each arm the reference 4-axis positioner (two tilts,
                          #   two cross shifts, soft limits, homed after each start)
motion_log = ""           # file: one JSON line per motion the simulated controllers start,
                          #   finish or halt (the truth of what the arms did)
camera = "on-demand"      # or "free-running": a camera as real ones are, exposing on its own
camera_queue = 4          #   into a queue of this many buffers (read oldest first), each
camera_exposure_ms = 10.0 #   exposure this long, with a timestamp (camera_timestamps)
camera_timestamps = true
projector_latency_ms = 20.0   # the simulated projectors switch this long after a command

[sim.faults]              # faults for demos and tests: line faults (probabilities per line),
drop_rx = 0.0             #   delay_s, lose_next_done, lose_next_ok, stick_next_move,
corrupt_rx = 0.0          #   restart_mid_move (the controller restarts halfway through the
ignore_estop_bytes = 0    #   next motion), ignore_estop_bytes (how many "!" bytes the
                          #   controller misses), camera_loss_at_s and camera_loss_for_s
                          #   (the camera delivers nothing in that window)
```

A bad value is refused at start with a message naming the file and the key.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from vision.geometry import Transform
from vision.planner import Limits, Tolerance


class ConfigError(ValueError):
    """A station config that cannot be used; the message names the file and the key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Positive = Annotated[float, Field(gt=0)]


class CameraConfig(_Section):
    source: str = "sim"
    channel: Literal["grey", "red", "green", "blue"] = "grey"  # a colour camera's laser channel
    rate_hz: float = Field(default=15.0, ge=0.5, le=1000)
    background_subtraction: bool | Literal["auto"] = "auto"  # app/darkframes.py
    record: str = ""
    trigger: Literal["free", "software", "hardware"] | None = None  # None: the source's own way
    queue: int = Field(default=4, ge=1, le=64)
    exposure_us: float | None = Field(default=None, gt=0, le=10_000_000)
    gain_db: float | None = Field(default=None, ge=-20, le=60)
    pixel_format: Literal["Mono8", "Mono12"] | None = None
    width: int | None = Field(default=None, gt=0)
    height: int | None = Field(default=None, gt=0)
    offset_x: int | None = Field(default=None, ge=0)
    offset_y: int | None = Field(default=None, ge=0)
    producer: str = ""
    features: dict[Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_]*$")], str] = {}

    @model_validator(mode="after")
    def _source_can(self) -> "CameraConfig":
        genicam = self.source.lower().startswith(("pylon://", "genicam://"))
        if not genicam:
            for key in ("pixel_format", "offset_x", "offset_y", "features"):
                if getattr(self, key):
                    raise ValueError(f"{key}: only a GenICam camera (pylon://, genicam://) takes it; "
                                     f"source is {self.source!r}")
            if self.trigger in ("software", "hardware") and self.source != "sim":
                raise ValueError(f"trigger = {self.trigger!r}: only a GenICam camera (pylon://, genicam://) or "
                                 f"the simulated one takes a trigger; source is {self.source!r} (free)")
        if self.source.lower().startswith("genicam://") and not self.producer:
            raise ValueError("producer: genicam:// needs the path of its GenTL producer (.cti)")
        return self


CONTROLLER_SCHEMES = ("sim://", "ur://")  # besides pyserial's own URLs and device paths


class SerialConfig(_Section):
    url: str = "sim://"
    reply_timeout_s: float = Field(default=0.5, ge=0.02, le=10)
    retries: int = Field(default=3, ge=0, le=20)
    heartbeat_ms: int = Field(default=250, ge=0, le=10000)


class CalibrationConfig(_Section):
    file: str = ""


class ArmConfig(_Section):
    rotvec_deg: Vec3 | None = None
    translation_mm: Vec3 | None = None
    controller: str = ""  # "": the [serial] url

    @model_validator(mode="after")
    def _both_or_neither(self) -> "ArmConfig":
        if (self.rotvec_deg is None) != (self.translation_mm is None):
            raise ValueError("rotvec_deg and translation_mm go together (the arm base's pose), or neither")
        return self

    @property
    def T_cam_base(self) -> Transform | None:
        if self.rotvec_deg is None:
            return None
        return Transform.from_rotvec_deg(self.rotvec_deg, self.translation_mm)


class LimitsConfig(_Section):
    max_step_deg: float = Field(default=Limits.max_step_deg, gt=0, le=45)
    max_step_mm: float = Field(default=Limits.max_step_mm, gt=0, le=1000)
    workspace_min_mm: Vec3 = list(Limits.workspace_min_mm)
    workspace_max_mm: Vec3 = list(Limits.workspace_max_mm)

    @model_validator(mode="after")
    def _a_box(self) -> "LimitsConfig":
        for axis, lo, hi in zip("xyz", self.workspace_min_mm, self.workspace_max_mm):
            if not lo < hi:
                raise ValueError(f"workspace_min_mm, workspace_max_mm: the minimum must be below the maximum on "
                                 f"every axis, got {axis} from {lo:g} to {hi:g}")
        return self

    @property
    def planner(self) -> Limits:
        return Limits(self.max_step_deg, self.max_step_mm, tuple(self.workspace_min_mm), tuple(self.workspace_max_mm))


class AlignmentConfig(_Section):
    mode: Literal["reference", "hold"] = "hold"
    hold: str = "K"
    reference: Vec3 | None = None  # None: the light planes' common normal
    target_mm: Vec3 | None = None  # None: halfway between the beams
    angle_tol_deg: float = Field(default=Tolerance.angle_deg, gt=0, le=5)
    offset_tol_mm: float = Field(default=Tolerance.offset_mm, gt=0, le=50)

    @model_validator(mode="after")
    def _a_direction(self) -> "AlignmentConfig":
        if self.reference is not None and sum(v * v for v in self.reference) < 1e-12:
            raise ValueError(f"reference: a direction (any length but zero), got {self.reference}")
        return self

    @property
    def tolerance(self) -> Tolerance:
        return Tolerance(self.angle_tol_deg, self.offset_tol_mm)


class LoopConfig(_Section):
    stable_frames: int = Field(default=10, ge=1, le=100)
    max_auto_steps: int = Field(default=10, ge=1)
    # A result counts as expected when within this fraction of the move (the arms'
    # actuation error, 3 sigma) plus the measurement's uncertainty.
    actuation_tolerance: float = Field(default=0.08, ge=0, le=1)
    max_frame_age_s: float = Field(default=1.5, ge=0.2, le=60)  # older: camera lost, the station faults
    max_view_age_s: float = Field(default=1.5, ge=0.2, le=60)  # an approval given on an older frame: 409
    verify_timeout_s: float = Field(default=10.0, ge=1, le=600)  # no verification after a move: fault


class ProjectorsConfig(_Section):
    enabled: list[str] = ["L1", "L2", "K1", "K2"]
    latency_ms: float = Field(default=30.0, ge=0, le=1000)


Probability = Annotated[float, Field(ge=0, le=1)]


class SimFaultsConfig(_Section):
    """Faults of the simulated station, for demos and tests (hardware/sim/controller.py's Faults)."""

    drop_rx: Probability = 0.0
    corrupt_rx: Probability = 0.0
    corrupt_tx: Probability = 0.0
    drop_tx: Probability = 0.0
    delay_s: float = Field(default=0.0, ge=0, le=10)
    lose_next_done: bool = False
    lose_next_ok: bool = False
    stick_next_move: bool = False
    restart_mid_move: bool = False
    restart_keeps_port: bool = False
    ignore_estop_bytes: int = Field(default=0, ge=0)
    hang_at_s: float | None = Field(default=None, ge=0)  # the controller reads nothing from this long after start
    hang_for_s: float = Field(default=1e9, gt=0)  # for this long (default: for good)
    camera_loss_at_s: float | None = Field(default=None, ge=0)  # the camera stops this long after start
    camera_loss_for_s: float = Field(default=1e9, gt=0)  # for this long (default: for good)


class SimConfig(_Section):
    seed: int = 0
    wall: bool = False
    start_tilt_deg: float = Field(default=5.0, ge=0, le=20)  # each beam's starting misalignment
    start_shift_mm: float = Field(default=10.0, ge=0, le=50)
    speed_mm_s: Positive = 20.0
    speed_deg_s: Positive = 5.0
    actuation_error: float = Field(default=0.02, ge=0, le=0.5)
    arm_kind: Literal["cartesian", "joint"] = "cartesian"
    motion_log: str = ""
    camera: Literal["on-demand", "free-running"] = "on-demand"
    camera_queue: int = Field(default=4, ge=1, le=64)
    camera_exposure_ms: float = Field(default=10.0, gt=0, le=1000)
    camera_timestamps: bool = True
    projector_latency_ms: float = Field(default=20.0, ge=0, le=1000)
    texture: float = Field(default=0.0, ge=0, le=0.5)  # the beams' albedo noise (0: clean matte paint)
    room_light: float | None = Field(default=None, ge=0, le=1)  # the room's light on a white surface; None: the rig's
    faults: SimFaultsConfig = SimFaultsConfig()


MIN_TOKEN_CHARS = 16


class TokenConfig(_Section):
    """One person's or one client's token: its ``name`` is who the audit log names."""

    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.@-]+$")]
    role: Literal["viewer", "operator", "admin"]
    token: Annotated[str, Field(min_length=MIN_TOKEN_CHARS, pattern=r"^[\x21-\x7e]+$")]


class AuthConfig(_Section):
    viewer_token: str = ""
    operator_token: str = ""
    admin_token: str = ""
    tokens: list[TokenConfig] = []


class StationConfig(_Section):
    camera: CameraConfig = CameraConfig()
    serial: SerialConfig = SerialConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    arms: dict[str, ArmConfig] = {}
    limits: LimitsConfig = LimitsConfig()
    alignment: AlignmentConfig = AlignmentConfig()
    loop: LoopConfig = LoopConfig()
    projectors: ProjectorsConfig = ProjectorsConfig()
    sim: SimConfig = SimConfig()
    auth: AuthConfig = AuthConfig()
    data_dir: str = "data"
    beam_radius_mm: float | None = Field(default=25.0, gt=0)  # None: the fit frees the radius

    @model_validator(mode="after")
    def _controllers(self) -> "StationConfig":
        urls = self.controller_urls()
        sims = [u.lower().startswith("sim://") for u in urls.values()]
        if any(sims) and not all(sims):
            keys = ", ".join("serial.url" if not arm else f"arms.{arm}.controller" for arm in urls)
            raise ValueError(f"{keys}: all controllers simulated (sim://) or none, got "
                             f"{', '.join(repr(u) for u in urls.values())}")
        if self.loop.max_frame_age_s < 3.0 / self.camera.rate_hz:
            raise ValueError(f"loop.max_frame_age_s = {self.loop.max_frame_age_s:g}: at least three frame periods "
                             f"of camera.rate_hz = {self.camera.rate_hz:g} ({3.0 / self.camera.rate_hz:.2f} s)")
        if self.camera.source == "sim":
            can = {"on-demand": ("software",), "free-running": ("free", "hardware")}[self.sim.camera]
            if self.camera.trigger not in (None, *can):
                raise ValueError(f"camera.trigger = {self.camera.trigger!r}: the simulated {self.sim.camera} camera "
                                 f"takes {' or '.join(can)} (sim.camera chooses the camera)")
        return self

    @property
    def trigger(self) -> str:
        """The camera's trigger: the config's, else the source's own way."""
        c = self.camera
        if c.trigger:
            return c.trigger
        if c.source == "sim":
            return "software" if self.sim.camera == "on-demand" else "free"
        return "software" if c.source.lower().startswith(("pylon://", "genicam://")) else "free"

    def controller_urls(self) -> dict[str, str]:
        """Each arm named in ``[arms]`` with its controller's URL (``[serial] url`` unless
        its own); the key ``""`` stands for the arms no section names, on ``[serial] url``
        (left out when every named arm has a controller of its own and the url is not set)."""
        urls = {label: arm.controller or self.serial.url for label, arm in self.arms.items()}
        own = [arm.controller for arm in self.arms.values()]
        if not any(own) or not all(own) or "url" in self.serial.model_fields_set:
            urls[""] = self.serial.url
        return urls

    @property
    def simulated(self) -> bool:
        """Whether the controllers are simulated ones (``sim://`` URLs)."""
        return all(u.lower().startswith("sim://") for u in self.controller_urls().values())


def load_config(path: str | Path | None) -> StationConfig:
    """Read a station config; ``None`` gives the defaults (the simulated station).

    Raises:
        ConfigError: unreadable file, bad TOML, or a bad key, named with the file.
    """
    if path is None:
        return StationConfig()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read station config: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        return StationConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {describe(exc)}") from None


def describe(exc: ValidationError) -> str:
    """``key.path: what is wrong; ...`` for every problem in a config."""
    def one(e) -> str:
        msg = e["msg"].removeprefix("Value error, ")
        return f"{'.'.join(str(p) for p in e['loc'])}: {msg}" if e["loc"] else msg

    return "; ".join(one(e) for e in exc.errors())


def arm_transforms(config: StationConfig) -> dict[str, Transform]:
    """Each arm's base pose in the camera frame, of those the config gives."""
    return {label: arm.T_cam_base for label, arm in config.arms.items() if arm.T_cam_base is not None}


@dataclass
class LoopSettings:
    """The loop's settings: the config's ``[alignment]``, ``[limits]`` and ``[loop]``
    sections, each taken whole (``ApprovalLoop.apply_settings``)."""

    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    # The reference direction when ``[alignment] reference`` gives none: the light planes' common normal.
    reference_default: np.ndarray | None = None
    # The misalignment's sigmas the calibration alone leaves (its file's quality): a bias
    # that no averaging of frames takes off, added to every uncertainty the loop judges by.
    calibration_sigma: dict[str, float] | None = None

    @property
    def reference(self) -> np.ndarray | None:
        r = self.alignment.reference
        return np.array(r, dtype=float) if r else self.reference_default
