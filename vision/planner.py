"""From two measured axes to the moves that make the beams coaxial (pure functions).

Everything is in the camera frame unless a name says otherwise. A beam's axis is taken
from its measurement: ``A`` and ``B`` its first and last axis points, ``M`` their midpoint,
``d`` the measured direction.

Modes:

- ``reference`` (the 1988 procedure): each beam rotates about the thesis' axis G, the line
  through ``M`` perpendicular to both ``d`` and the reference direction ``r`` (for
  ``r = y`` this is the thesis' ``(-d_z, 0, d_x)``), by the angle between ``d`` and ``r``,
  so that it becomes parallel to ``r``; then both translate, perpendicular to ``r``, onto
  the alignment line through the target point H (by default halfway between the beams).
- ``hold``: one beam stays; the other rotates about the line through its ``M``
  perpendicular to both directions onto the held beam's direction, then translates
  perpendicular to it onto the held beam's axis: the fewest motions, one arm.

Steps larger than the limits are split into equal parts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vision.geometry import (Axis, Transform, angle_between_deg, distance_to_line, rotation_about,
                             rotvec_deg_from_rotation, unit)

MODES = ("reference", "hold")


class PlanError(ValueError):
    """No plan can be made (a beam not found, a move outside the workspace); says why."""


@dataclass(frozen=True)
class Limits:
    """Step limits and the workspace box (camera frame) a beam's midpoint must stay in."""

    max_step_deg: float = 5.0
    max_step_mm: float = 20.0
    workspace_min_mm: tuple[float, float, float] = (-900.0, -500.0, 150.0)
    workspace_max_mm: tuple[float, float, float] = (900.0, 500.0, 1500.0)


@dataclass(frozen=True)
class Step:
    """One primitive move of one beam, camera frame.

    ``rotate``: about the line through ``axis_point_mm`` along ``axis_direction`` by
    ``angle_deg`` (right-hand rule). ``translate``: by ``vector_mm``.
    """

    beam: str
    kind: str
    axis_point_mm: np.ndarray | None = None
    axis_direction: np.ndarray | None = None
    angle_deg: float = 0.0
    vector_mm: np.ndarray | None = None

    def matrix(self) -> tuple[np.ndarray, np.ndarray]:
        """The step as ``p' = R p + t`` in the camera frame."""
        if self.kind == "rotate":
            R = rotation_about(self.axis_direction, math.radians(self.angle_deg))
            return R, self.axis_point_mm - R @ self.axis_point_mm
        return np.eye(3), np.asarray(self.vector_mm, dtype=float)

    def in_base(self, T_cam_base: Transform) -> tuple[np.ndarray, np.ndarray]:
        """The same move as a rigid delta in the arm's base frame: ``(rotvec_deg, translation_mm)``.

        With ``p_cam = R_cb p_base + t_cb``, a camera-frame delta ``(R, t)`` is, in the base
        frame, ``R_b = R_cb^T R R_cb`` and ``t_b = R_cb^T (R t_cb + t - t_cb)``.
        """
        R, t = self.matrix()
        R_cb, t_cb = T_cam_base.R, T_cam_base.t
        R_b = R_cb.T @ R @ R_cb
        t_b = R_cb.T @ (R @ t_cb + t - t_cb)
        return rotvec_deg_from_rotation(R_b), t_b

    def to_json(self, T_cam_base: Transform | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {"cylinder": self.beam, "kind": self.kind}
        if self.kind == "rotate":
            out.update(axis_point=_r(self.axis_point_mm, 4), axis_direction=_r(self.axis_direction, 9),
                       angle_deg=round(self.angle_deg, 6))
        else:
            out["vector_mm"] = _r(self.vector_mm, 5)
        if T_cam_base is not None:
            out["move"] = move_json(self.beam, *self.in_base(T_cam_base))
        return out


def move_json(arm: str, rotvec_deg, translation_mm) -> dict[str, Any]:
    """A move in arm ``arm``'s base frame as the plan's JSON gives it (``"move"`` of a step)."""
    return {"frame": f"base_{arm}", "rotvec_deg": _r(rotvec_deg, 6), "translation_mm": _r(translation_mm, 5)}


@dataclass(frozen=True)
class Plan:
    mode: str
    steps: tuple[Step, ...]
    predicted: dict[str, float]
    target_mm: np.ndarray | None = None
    reference: np.ndarray | None = None
    axes_after: dict[str, Axis] = field(default_factory=dict)
    axes_before: dict[str, Axis] = field(default_factory=dict)
    fraction: float = 1.0  # of the whole move that the steps make

    def translations_mm(self) -> dict[str, np.ndarray]:
        """Each moving beam's whole translation (camera frame), its steps summed."""
        out: dict[str, np.ndarray] = {}
        for s in self.steps:
            if s.kind == "translate":
                out[s.beam] = out.get(s.beam, np.zeros(3)) + np.asarray(s.vector_mm, dtype=float)
        return out

    def to_json(self, T_cam_base: dict[str, Transform] | None = None) -> dict[str, Any]:
        T = T_cam_base or {}
        return {"mode": self.mode, "steps": [s.to_json(T.get(s.beam)) for s in self.steps],
                "predicted": {k: round(v, 6) for k, v in self.predicted.items()}, "fraction": self.fraction,
                "translation_words": {b: in_camera_words(v) for b, v in self.translations_mm().items()}}


CAMERA_WORDS = (("right", "left"), ("down", "up"), ("away from the camera", "toward the camera"))


def in_camera_words(vector_mm) -> str:
    """A translation as the camera sees it, "45.0 mm toward the camera, 12.0 mm left": each
    part of at least a tenth of the whole, the largest first (the camera frame: x to the
    image's right, y down, z along the view, away from the camera)."""
    v = np.asarray(vector_mm, dtype=float)
    n = float(np.linalg.norm(v))
    if not n >= 0.05:
        return "none"
    parts = sorted(((abs(c), CAMERA_WORDS[i][0] if c > 0 else CAMERA_WORDS[i][1]) for i, c in enumerate(v)
                    if abs(c) >= 0.1 * n), reverse=True)
    return ", ".join(f"{size:.1f} mm {word}" for size, word in parts)


def _r(v, digits):
    return [round(float(x), digits) for x in v]


def axes_from_measurement(measurement: dict[str, Any]) -> dict[str, Axis]:
    """The found beams of a ``trussalign measure`` line.

    Raises:
        PlanError: a beam not found (with its reason), or a malformed measurement.
    """
    if "error" in measurement:
        raise PlanError(f"the measurement has no beams: {measurement['error']}")
    axes = {}
    try:
        for c in measurement["cylinders"]:
            if not c.get("found"):
                raise PlanError(f"beam {c.get('label')} not found: {c.get('reason', 'no reason given')}")
            pts = np.asarray(c["axis_points"], dtype=float)
            d = np.asarray(c["direction"], dtype=float)
            if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.isfinite(pts).all():
                raise PlanError(f"beam {c['label']}: axis_points must be two or more [x, y, z]")
            if d.shape != (3,) or not np.isfinite(d).all() or not np.linalg.norm(d) > 0:
                raise PlanError(f"beam {c['label']}: direction must be a finite, non-zero [dx, dy, dz]")
            axes[c["label"]] = Axis(c["label"], pts, unit(d), float(c.get("direction_sigma_deg") or 0.0),
                                    float(c.get("position_sigma_mm") or 0.0))
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, PlanError):
            raise
        raise PlanError(f"malformed measurement: {exc}") from None
    return axes


def reference_direction(calibration) -> np.ndarray:
    """The light planes' common normal (their sign-aligned mean), the 1988 reference."""
    normals = [p.normal for p in calibration.planes]
    return unit(np.sum([n if n @ normals[0] >= 0 else -n for n in normals], axis=0))


def misalignment(a: Axis, b: Axis) -> dict[str, float]:
    """The one definition: the angle between the axes, and the largest distance from any
    axis point of one beam to the other beam's axis line."""
    offset = max(float(distance_to_line(a.points_mm, b.points_mm[0], b.direction).max()),
                 float(distance_to_line(b.points_mm, a.points_mm[0], a.direction).max()))
    return {"angle_deg": angle_between_deg(a.direction, b.direction), "offset_mm": offset}


def misalignment_sigma(a: Axis, b: Axis, sigma_a: tuple[float, float], sigma_b: tuple[float, float]) -> dict[str, float]:
    """Standard deviations of ``misalignment(a, b)`` from each axis' own (direction deg,
    position mm): the angle's from both directions; the offset's from both positions and
    from each direction error at its lever (the offset is read off one beam's axis line
    carried to the other beam's axis points)."""
    lever = max(float(np.linalg.norm(p - other.midpoint_mm)) for axis, other in ((a, b), (b, a))
                for p in axis.points_mm)
    return {"angle_deg": math.hypot(sigma_a[0], sigma_b[0]),
            "offset_mm": math.sqrt(sum(s[1] ** 2 + (math.radians(s[0]) * lever) ** 2 for s in (sigma_a, sigma_b)))}


@dataclass(frozen=True)
class Tolerance:
    """How near coaxial is coaxial: the station's ``[alignment]`` tolerances (their one
    default), which the loop decides by and a calibration is judged against."""

    angle_deg: float = 0.05
    offset_mm: float = 0.1

    def to_json(self) -> dict[str, float]:
        return {"angle_deg": self.angle_deg, "offset_mm": self.offset_mm}


def coaxial(mis: dict[str, float], tolerance: Tolerance = Tolerance()) -> bool:
    return mis["angle_deg"] < tolerance.angle_deg and mis["offset_mm"] < tolerance.offset_mm


def apply_step(axis: Axis, step: Step) -> Axis:
    """The axis after a step of its beam."""
    if step.beam != axis.label:
        return axis
    R, t = step.matrix()
    return Axis(axis.label, axis.points_mm @ R.T + t, R @ axis.direction)


def _split(step: Step, limits: Limits) -> list[Step]:
    if step.kind == "rotate":
        n = max(1, math.ceil(abs(step.angle_deg) / limits.max_step_deg - 1e-12))
        return [Step(step.beam, "rotate", step.axis_point_mm, step.axis_direction, step.angle_deg / n)] * n
    size = float(np.linalg.norm(step.vector_mm))
    n = max(1, math.ceil(size / limits.max_step_mm - 1e-12))
    return [Step(step.beam, "translate", vector_mm=step.vector_mm / n)] * n


def _rotation_onto(axis: Axis, target_dir: np.ndarray) -> Step | None:
    """Rotate a beam about the line through its midpoint perpendicular to both its
    direction and ``target_dir`` (the thesis' G), so that it becomes parallel to it."""
    d = axis.direction
    r = target_dir if d @ target_dir >= 0 else -target_dir
    k = np.cross(d, r)
    s = float(np.linalg.norm(k))
    if s < 1e-15:
        return None
    angle = math.degrees(math.atan2(s, float(d @ r)))
    return Step(axis.label, "rotate", axis.midpoint_mm.copy(), k / s, angle)


def plan(axes: dict[str, Axis], *, mode: str = "reference", reference: np.ndarray | None = None,
         hold: str | None = None, target_mm: np.ndarray | None = None, limits: Limits = Limits(),
         fraction: float = 1.0) -> Plan:
    """Plan the moves that make two measured beams coaxial.

    Args:
        axes: The two beams' measured axes, by label.
        mode: ``reference`` or ``hold``.
        reference: Reference direction (``reference`` mode), e.g. the light planes' normal.
        hold: Label of the beam that stays (``hold`` mode; default the second beam).
        target_mm: A point H on the alignment line (``reference`` mode; default halfway
            between the beams' midpoints).
        limits: Step limits and the workspace box.
        fraction: Of the whole move, to make in this plan (0 < fraction <= 1): each rotation
            and translation scaled by it, for an operator who asked for a smaller step; the
            prediction is then what that part leaves.

    Raises:
        PlanError: not two beams, an unknown mode or beam, a fraction outside (0, 1], or a
            move leaving the workspace.
    """
    if not (math.isfinite(fraction) and 0 < fraction <= 1):
        raise PlanError(f"fraction: expected a number in (0, 1], got {fraction!r}")
    if mode not in MODES:
        raise PlanError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if len(axes) != 2:
        raise PlanError(f"alignment needs two beams, the measurement has {len(axes)}")
    labels = list(axes)
    raw: list[Step] = []
    if mode == "reference":
        if reference is None:
            raise PlanError("reference mode needs a reference direction")
        r = unit(reference)
        r = r if r @ axes[labels[0]].direction >= 0 else -r
        after = {}
        for label in labels:
            step = _rotation_onto(axes[label], r)
            if step is not None:
                raw.append(step)
            after[label] = apply_step(axes[label], step) if step else axes[label]
        h = 0.5 * (after[labels[0]].midpoint_mm + after[labels[1]].midpoint_mm) if target_mm is None \
            else np.asarray(target_mm, dtype=float)
        for label in labels:
            v = h - after[label].midpoint_mm
            v = v - (v @ r) * r
            raw.append(Step(label, "translate", vector_mm=v))
    else:
        held = labels[-1] if hold is None else hold
        if held not in axes:
            raise PlanError(f"--hold: no beam {held!r} in the measurement (beams: {', '.join(labels)})")
        mover = next(l for l in labels if l != held)
        k = axes[held]
        step = _rotation_onto(axes[mover], k.direction)
        moved = apply_step(axes[mover], step) if step else axes[mover]
        if step is not None:
            raw.append(step)
        v = k.midpoint_mm - moved.midpoint_mm
        v = v - (v @ k.direction) * k.direction
        raw.append(Step(mover, "translate", vector_mm=v))
        r = None
        h = None
    if fraction < 1:
        raw = [Step(s.beam, "rotate", s.axis_point_mm, s.axis_direction, s.angle_deg * fraction) if s.kind == "rotate"
               else Step(s.beam, "translate", vector_mm=s.vector_mm * fraction) for s in raw]
    steps = [part for s in raw for part in _split(s, limits) if not _negligible(part)]
    final = dict(axes)
    lo, hi = np.asarray(limits.workspace_min_mm), np.asarray(limits.workspace_max_mm)
    for s in steps:
        final[s.beam] = apply_step(final[s.beam], s)
        m = final[s.beam].midpoint_mm
        if np.any(m < lo) or np.any(m > hi):
            raise PlanError(f"beam {s.beam} would leave the workspace: its middle would be at "
                            f"{np.round(m, 1).tolist()} mm, outside {lo.tolist()}..{hi.tolist()}")
    predicted = misalignment(final[labels[0]], final[labels[1]])
    return Plan(mode, tuple(steps), predicted, h, r, final, dict(axes), fraction)


def step_paths(plan: Plan, beyond_mm: float = 40.0) -> list[tuple[Step, np.ndarray]]:
    """How each step moves its beam, as a path to draw (camera frame, mm), chained step
    after step: a translation, the straight path of the beam's middle; a rotation, the
    arc (at its real angle) that the beam's end, ``beyond_mm`` past its last axis point,
    sweeps about G."""
    mids = {k: a.midpoint_mm for k, a in plan.axes_before.items()}
    ends = {k: a.midpoint_mm + (0.5 * float(np.linalg.norm(a.points_mm[-1] - a.points_mm[0])) + beyond_mm) * a.direction
            for k, a in plan.axes_before.items()}
    out = []
    for step in plan.steps:
        mid, end = mids[step.beam], ends[step.beam]
        if step.kind == "rotate":
            path = np.array([rotation_about(step.axis_direction, math.radians(step.angle_deg * t)) @
                             (end - step.axis_point_mm) + step.axis_point_mm for t in np.linspace(0, 1, 9)])
            R, t = step.matrix()
            mids[step.beam], ends[step.beam] = R @ mid + t, path[-1]
        else:
            path = np.array([mid, mid + step.vector_mm])
            mids[step.beam], ends[step.beam] = mid + step.vector_mm, end + step.vector_mm
        out.append((step, path))
    return out


def _negligible(step: Step) -> bool:
    if step.kind == "rotate":
        return abs(step.angle_deg) < 1e-9
    return float(np.linalg.norm(step.vector_mm)) < 1e-9
