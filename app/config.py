"""The station config: one TOML file, every key with a default that gives the simulated station.

```toml
data_dir = "data"         # the audit log (audit.sqlite3) lives here
beam_radius_mm = 25.0     # the beams' radius, held fixed by the fit

[camera]
source = "sim"            # "sim"; a device index ("0"); "/dev/video0"; a stream URL; a video
                          # file; or "replay:<folder or glob>"
channel = "grey"          # or "red", "green", "blue": a colour camera's channel of the lasers
rate_hz = 15.0
background_subtraction = false   # alternate lit and dark frames, measure with the dark one:
                          # in room light, and on dirty or textured beams (whose albedo the
                          # dark frame shows, and the measurement divides out)
record = ""               # folder to record every frame and its measurement to
# width, height, exposure, gain: passed to OpenCV where the backend allows

[serial]
url = "sim://"            # any pyserial URL: "/dev/ttyUSB0", "socket://host:port"; "sim://"
                          # starts the simulated station ([sim]) and opens its controller
reply_timeout_s = 0.5
retries = 3

[calibration]
file = ""                 # "": the simulated station's own calibration

[arms.L]                  # the pose of arm L's base in the camera frame (hand-eye:
rotvec_deg = [90.0, 0.0, 0.0]               #   trussalign calibrate arms); without [arms],
translation_mm = [-520.0, 300.0, 520.0]     #   the simulated arms' true poses, and on a real
                                            #   station no move of that arm is approved

[limits]
max_step_deg = 5.0        # larger steps are split
max_step_mm = 20.0
workspace_min_mm = [-900.0, -500.0, 150.0]   # box (camera frame) a beam's middle stays in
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

[sim.faults]              # faults for demos and tests: line faults (probabilities per line),
drop_rx = 0.0             #   delay_s, lose_next_done, stick_next_move, ignore_estop_bytes (how
corrupt_rx = 0.0          #   many "!" bytes the controller misses), camera_loss_at_s and
ignore_estop_bytes = 0    #   camera_loss_for_s (the camera delivers nothing in that window)
```

A bad value is refused at start with a message naming the file and the key.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from vision.geometry import Transform
from vision.planner import Limits


class ConfigError(ValueError):
    """A station config that cannot be used; the message names the file and the key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Positive = Annotated[float, Field(gt=0)]


class CameraConfig(_Section):
    source: str = "sim"
    channel: Literal["grey", "red", "green", "blue"] = "grey"  # a colour camera's laser channel
    rate_hz: Positive = 15.0
    background_subtraction: bool = False
    record: str = ""
    width: int | None = Field(default=None, gt=0)
    height: int | None = Field(default=None, gt=0)
    exposure: float | None = None
    gain: float | None = None


class SerialConfig(_Section):
    url: str = "sim://"
    reply_timeout_s: Positive = 0.5
    retries: int = Field(default=3, ge=0, le=20)


class CalibrationConfig(_Section):
    file: str = ""


class ArmConfig(_Section):
    rotvec_deg: Vec3
    translation_mm: Vec3

    @property
    def T_cam_base(self) -> Transform:
        return Transform.from_rotvec_deg(self.rotvec_deg, self.translation_mm)


class LimitsConfig(_Section):
    max_step_deg: Positive = 5.0
    max_step_mm: Positive = 20.0
    workspace_min_mm: Vec3 = [-900.0, -500.0, 150.0]
    workspace_max_mm: Vec3 = [900.0, 500.0, 1500.0]

    @property
    def planner(self) -> Limits:
        return Limits(self.max_step_deg, self.max_step_mm, tuple(self.workspace_min_mm), tuple(self.workspace_max_mm))


class AlignmentConfig(_Section):
    mode: Literal["reference", "hold"] = "hold"
    hold: str = "K"
    reference: Vec3 | None = None  # None: the light planes' common normal
    target_mm: Vec3 | None = None  # None: halfway between the beams
    angle_tol_deg: Positive = 0.05
    offset_tol_mm: Positive = 0.1


class LoopConfig(_Section):
    stable_frames: int = Field(default=10, ge=1, le=100)
    max_auto_steps: int = Field(default=10, ge=1)
    # A result counts as expected when within this fraction of the move (the arms'
    # actuation error, 3 sigma) plus the measurement's uncertainty.
    actuation_tolerance: float = Field(default=0.08, ge=0, le=1)
    max_frame_age_s: float = Field(default=1.5, gt=0, le=60)  # older: camera lost, the station faults
    verify_timeout_s: float = Field(default=10.0, gt=0, le=600)  # no verification after a move: fault


class ProjectorsConfig(_Section):
    enabled: list[str] = ["L1", "L2", "K1", "K2"]


Probability = Annotated[float, Field(ge=0, le=1)]


class SimFaultsConfig(_Section):
    """Faults of the simulated station, for demos and tests (hardware/sim/controller.py's Faults)."""

    drop_rx: Probability = 0.0
    corrupt_rx: Probability = 0.0
    corrupt_tx: Probability = 0.0
    drop_tx: Probability = 0.0
    delay_s: float = Field(default=0.0, ge=0, le=10)
    lose_next_done: bool = False
    stick_next_move: bool = False
    ignore_estop_bytes: int = Field(default=0, ge=0)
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

    @property
    def simulated(self) -> bool:
        """Whether the controller is the simulated one (a ``sim://`` URL)."""
        return self.serial.url.lower().startswith("sim://")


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
    return "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())


def arm_transforms(config: StationConfig) -> dict[str, Transform]:
    """Each arm's base pose in the camera frame, from the config."""
    return {label: arm.T_cam_base for label, arm in config.arms.items()}

