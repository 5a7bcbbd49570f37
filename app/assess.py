"""What the approval loop decides, as functions of the frames and the settings alone.

No lock, no thread, no clock: the loop (``app/loop.py``) holds the state and calls these.

- ``assess``: the window of stable frames averaged, the misalignment the loop decides on
  and its standard deviations (of the mean, and of one frame).
- ``moved``: whether a new frame differs from the window beyond its noise.
- ``too_uncertain``: why the station cannot tell coaxial from not ("" when it can).
- ``still_aligned``: ALIGNED's hysteresis (held until a clear margin beyond the tolerance).
- ``verdict``: whether a move's measured result is what it predicted.
- ``frame_limit_s``: how old the newest frame may be before the camera counts as lost.

A beam's sigmas are ``(direction deg, position mm)``, as ``vision.geometry.Axis`` carries them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vision.geometry import Axis, angle_between_deg, unit
from vision.planner import Tolerance, misalignment, misalignment_sigma

Window = list[dict[str, Axis]]  # the stable frames' axes, oldest first, by beam label

UNCERTAIN = "measurement too uncertain for the tolerances"
UNCERTAIN_TOLERANCES = 2.0  # one frame's sigma beyond this many tolerances: no proposal
# A frame has moved when it is this many of its sigmas from the window (with these floors).
MOVED_SIGMAS, MOVED_FLOOR_DEG, MOVED_FLOOR_MM = 4.0, 0.02, 0.05
FIRST_FRAME_S = 10.0  # the first frame may take this long (a camera opening, a first render)
SLOW_CAMERA_S = 20.0  # a camera's own time to make a frame (a render) is allowed for up to this
# While suspended (a calibration capture: nothing moves, and the camera may render or expose
# a new view for a while), frames may be this late; the capture itself gives up sooner.
SUSPENDED_FRAME_S = 20.0


@dataclass(frozen=True)
class Assessment:
    """A window's measurement: the mean axes and the misalignment between them.

    Attributes:
        axes: The window's mean axis of each beam.
        axis_sigma: Each mean axis' (direction deg, position mm) standard deviations.
        misalignment: ``vision.planner.misalignment`` of the mean axes.
        uncertainty: The misalignment's standard deviations (of the mean, the calibration's
            own included).
        frame_sigma: One frame's (what averaging a still scene cannot take off: texture, a
            pose's own bias), the calibration's included.
    """

    axes: dict[str, Axis]
    axis_sigma: dict[str, tuple[float, float]]
    misalignment: dict[str, float]
    uncertainty: dict[str, float]
    frame_sigma: dict[str, float]

    def averaged(self, tolerance: Tolerance) -> dict:
        """What ``GET /status`` shows of it (``averaged``)."""
        return {"misalignment": self.misalignment, "uncertainty": self.uncertainty,
                "tolerance": tolerance.to_json()}


def average(window: Window) -> tuple[dict[str, Axis], dict[str, tuple[float, float]]]:
    """Mean axes over the window, and the standard deviation of those means: the scatter
    between frames or the fits' own sigmas, whichever is larger, over sqrt(frames)."""
    labels = list(window[0])
    axes, sigma = {}, {}
    n = len(window)
    for lab in labels:
        pts = np.array([w[lab].points_mm for w in window])
        dirs = np.array([w[lab].direction * np.sign(w[lab].direction @ window[0][lab].direction) for w in window])
        axes[lab] = Axis(lab, pts.mean(axis=0), unit(dirs.mean(axis=0)))
        spread_dir = math.degrees(float(np.sqrt(np.sum(dirs.var(axis=0))))) if n > 1 else 0.0
        spread_pos = float(np.sqrt(np.sum(pts.var(axis=0), axis=-1)).max()) if n > 1 else 0.0
        fit_dir = float(np.mean([w[lab].direction_sigma_deg for w in window]))
        fit_pos = float(np.mean([w[lab].position_sigma_mm for w in window]))
        sigma[lab] = (max(spread_dir, fit_dir) / math.sqrt(n), max(spread_pos, fit_pos) / math.sqrt(n))
    return axes, sigma


def moved(window: Window, axes: dict[str, Axis]) -> str:
    """How a frame's axes differ from the window's mean beyond both their noises
    (``MOVED_SIGMAS`` of the combined sigma, with floors), e.g. ``"beam L moved 3.2 mm
    (40 sigma)"``, or "" when they do not (a beam the window does not have: "beam X appeared")."""
    mean, sigma = average(window)
    for lab, axis in axes.items():
        if lab not in mean:
            return f"beam {lab} appeared"
        s_dir = math.hypot(axis.direction_sigma_deg, sigma[lab][0])
        s_pos = math.hypot(axis.position_sigma_mm, sigma[lab][1])
        turn = angle_between_deg(axis.direction, mean[lab].direction)
        if turn > MOVED_SIGMAS * s_dir + MOVED_FLOOR_DEG:
            return f"beam {lab} turned {turn:.3f} deg ({turn / max(s_dir, 1e-12):.0f} sigma)"
        shift = float(np.linalg.norm(axis.points_mm - mean[lab].points_mm, axis=1).max())
        if shift > MOVED_SIGMAS * s_pos + MOVED_FLOOR_MM:
            return f"beam {lab} moved {shift:.2f} mm ({shift / max(s_pos, 1e-12):.0f} sigma)"
    return ""


def assess(window: Window, calibration_sigma: dict[str, float] | None = None) -> Assessment:
    """The window's measurement with its uncertainty; the calibration's own sigmas (a bias
    no averaging takes off) are added to both the mean's and one frame's."""
    mean, sigma = average(window)
    a, b = list(mean)

    def spread(per_beam: dict[str, tuple[float, float]]) -> dict[str, float]:
        out = misalignment_sigma(mean[a], mean[b], per_beam[a], per_beam[b])
        return {k: math.hypot(v, calibration_sigma[k]) for k, v in out.items()} if calibration_sigma else out

    one_frame = {lab: (float(np.mean([w[lab].direction_sigma_deg for w in window])),
                       float(np.mean([w[lab].position_sigma_mm for w in window]))) for lab in (a, b)}
    return Assessment(mean, sigma, misalignment(mean[a], mean[b]), spread(sigma), spread(one_frame))


def too_uncertain(m: Assessment, tolerance: Tolerance, calibration_sigma: dict[str, float] | None = None) -> str:
    """Why the station cannot tell coaxial from not, or "" when it can.

    One frame's uncertainty includes what averaging frames of a still scene cannot take off
    (texture, dirt, a pose's own bias). Averaging the window takes the sensor's noise down
    about three times; at twice the tolerances the rest could still be as large as the
    tolerance twice over: no proposal, and no ALIGNED.
    """
    f = m.frame_sigma
    if f["angle_deg"] <= UNCERTAIN_TOLERANCES * tolerance.angle_deg and \
            f["offset_mm"] <= UNCERTAIN_TOLERANCES * tolerance.offset_mm:
        return ""
    return (f"{UNCERTAIN}: one frame's angle sigma {f['angle_deg']:.3f} deg, offset sigma {f['offset_mm']:.3f} mm "
            f"(at most {UNCERTAIN_TOLERANCES:g} x the tolerances {tolerance.angle_deg:g} deg, {tolerance.offset_mm:g} mm"
            + (f"; the calibration alone {calibration_sigma['angle_deg']:.3f} deg, "
               f"{calibration_sigma['offset_mm']:.3f} mm" if calibration_sigma else "")
            + "); clean the beams, take a dark frame, calibrate again or widen the tolerances")


def still_aligned(m: Assessment, tolerance: Tolerance) -> bool:
    """Whether a station already ALIGNED stays so: until the averaged misalignment leaves
    the tolerance by a clear margin, never on noise: half the tolerance, or three of its
    standard deviations (noise and each pose's own bias) when they are larger."""
    sigma_angle = math.hypot(m.uncertainty["angle_deg"], m.frame_sigma["angle_deg"])
    sigma_offset = math.hypot(m.uncertainty["offset_mm"], m.frame_sigma["offset_mm"])
    return (m.misalignment["angle_deg"] <= tolerance.angle_deg + max(0.5 * tolerance.angle_deg, 3 * sigma_angle) and
            m.misalignment["offset_mm"] <= tolerance.offset_mm + max(0.5 * tolerance.offset_mm, 3 * sigma_offset))


def lever_mm(axes: dict[str, Axis]) -> float:
    """How far a rotation's error carries: half the longest beam's axis-point span."""
    return max(float(np.linalg.norm(a.points_mm[-1] - a.points_mm[0])) / 2 for a in axes.values())


def verdict(*, before: dict[str, float], predicted: dict[str, float], measured: dict[str, float],
            uncertainty: dict[str, float], frame_sigma: dict[str, float], lever_mm: float,
            actuation_tolerance: float) -> dict:
    """A move's result against its prediction.

    The expected difference: the arms' actuation error (``actuation_tolerance`` of the
    misalignment the move removed, the angle's error carried over ``lever_mm`` into the
    offset) plus three sigmas of the measurement (averaging removes noise, not each pose's
    own bias: the single frame's sigma bounds it from below), with small floors.

    Args:
        before: The misalignment the move was proposed from.
        predicted: What the plan predicted after it.
        measured: What the frames after it measured.
        uncertainty, frame_sigma: The proposal's sigmas (``Assessment``).
        lever_mm: How far a rotation's error carries (half a beam's axis-point span).

    Returns:
        ``before``, ``predicted``, ``measured``, ``surprise_beyond`` (the excess over the
        prediction a result may have: not the alignment's tolerance) and ``surprise`` (the
        measured misalignment beyond the prediction by more than that).
    """
    sys_angle = math.hypot(uncertainty["angle_deg"], frame_sigma["angle_deg"])
    sys_offset = math.hypot(uncertainty["offset_mm"], frame_sigma["offset_mm"])
    tol_angle = actuation_tolerance * before["angle_deg"] + 3 * sys_angle + 0.01
    tol_offset = actuation_tolerance * (before["offset_mm"] + lever_mm * math.radians(before["angle_deg"])) \
        + 3 * sys_offset + 0.05
    surprise = (measured["angle_deg"] - predicted["angle_deg"] > tol_angle or
                measured["offset_mm"] - predicted["offset_mm"] > tol_offset)
    return {"before": before, "predicted": predicted, "measured": measured,
            "surprise_beyond": {"angle_deg": tol_angle, "offset_mm": tol_offset}, "surprise": surprise}


def frame_limit_s(max_frame_age_s: float, making_s: float, *, first: bool, suspended: bool) -> float:
    """How old the newest frame may be before the camera counts as lost: ``max_frame_age_s``
    beyond the camera's own time to make frames (``making_s``: the newest frame's and the
    next one's so far, ``Frame.made_s``, ``CameraSource.making_s``: a simulated camera's
    renders, slow on a loaded machine; 0 for a real camera), that time at most
    ``SLOW_CAMERA_S``; longer for the first frame and while a calibration capture has the
    station (``suspended``)."""
    limit = max_frame_age_s + min(max(making_s, 0.0), SLOW_CAMERA_S)
    if first:
        limit = max(limit, FIRST_FRAME_S)
    return max(limit, SUSPENDED_FRAME_S) if suspended else limit
