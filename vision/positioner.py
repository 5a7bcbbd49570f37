"""What an arm can do, and the planner's moves made with it (pure functions).

A controller describes each arm it drives (protocol v3's ``CAPS``, hardware/PROTOCOL.md):
its kind, the axes it has, their soft limits, speeds and accelerations. An arm's
*position* ``q`` is in its own terms: a ``cartesian`` arm's is the beam's pose in the
arm's base frame (``rx, ry, rz`` rotation vector in degrees, ``tx, ty, tz`` in mm); a
``joint`` arm's is its axis values. The planner works with lines in the camera frame;
``realise`` turns each of its steps into the position the arm should go to, within the
degrees of freedom and the soft limits, and says what the moves really leave.

A beam is a cylinder: roll about its own axis and a slide along it change nothing. So an
arm needs only two tilts and two cross shifts, and every move is judged on the beam's
*line* (its direction and where it passes), never on the full pose.

Frames: ``T_base_beam`` is a beam's pose in its arm's base frame; a delta ``D`` moves it to
``D @ T_base_beam`` (the protocol's ``MOVE``); ``T_cam_base`` an arm's base in the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from vision.geometry import Axis, Transform, rotation_about, unit
from vision.planner import Plan, misalignment

POSE_AXES = ("rx", "ry", "rz", "tx", "ty", "tz")
MECHANISMS = ("pose", "gonio4")  # pose: a cartesian arm; gonio4: two goniometers on a y-z stage
LEVER_MM = 100.0  # a direction error weighs as the offset it makes this far along the beam
LIMIT_SLACK = 1e-6  # a solved axis this close to a bound counts as at the bound


class CapsError(ValueError):
    """A controller's ``CAPS`` answer that cannot be used; names the field."""


class LimitsError(ValueError):
    """A move that would take an arm beyond its soft limits; names the arm and the axis."""


@dataclass(frozen=True)
class ArmModel:
    """One arm as its controller describes it (``CAPS``).

    Attributes:
        arm: Its label.
        kind: ``cartesian`` (positions are poses) or ``joint`` (axis values).
        mechanism: ``pose`` for cartesian arms; ``gonio4`` (axes a, b deg; y, z mm):
            ``T = Trans(0, y, z) Trans(c) Rz(a) Ry(b) Trans(-c)``, c the ``centre_mm``.
        axes, units: Each axis' name and unit (``deg`` or ``mm``).
        dof: The freedoms of the beam's pose it can change (subset of ``POSE_AXES``); a
            cartesian arm moves only those axes.
        resolution, lower, upper, speed, accel: Per axis, in its unit (per s, per s^2).
        queue: How many moves its controller queues.
        homing: Whether it must be homed after each start of its controller.
        centre_mm: A joint mechanism's centre of rotation, base frame.
    """

    arm: str
    kind: str = "cartesian"
    mechanism: str = "pose"
    axes: tuple[str, ...] = POSE_AXES
    units: tuple[str, ...] = ("deg",) * 3 + ("mm",) * 3
    dof: frozenset[str] = frozenset(POSE_AXES)
    resolution: tuple[float, ...] = (1e-6,) * 6
    lower: tuple[float, ...] = (-math.inf,) * 6
    upper: tuple[float, ...] = (math.inf,) * 6
    speed: tuple[float, ...] = (5.0,) * 3 + (20.0,) * 3
    accel: tuple[float, ...] = (math.inf,) * 6
    queue: int = 1
    homing: bool = False
    centre_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    # ----- the CAPS line ----------------------------------------------------------------
    @classmethod
    def from_caps(cls, fields: dict[str, str]) -> "ArmModel":
        """The model from a ``CAPS`` answer's ``key=value`` fields.

        Raises:
            CapsError: a field missing or malformed, named with what was expected.
        """
        def get(key: str) -> str:
            if key not in fields:
                raise CapsError(f"CAPS of arm {fields.get('arm', '?')}: no field {key!r}")
            return fields[key]

        def numbers(key: str, n: int, allow_inf: bool = False) -> tuple[float, ...]:
            try:
                v = tuple(float(x) for x in get(key).split(","))
            except ValueError:
                raise CapsError(f"CAPS field {key}: expected {n} comma-separated numbers, got {get(key)!r}") from None
            if len(v) != n or not all(math.isfinite(x) or (allow_inf and math.isinf(x)) for x in v):
                raise CapsError(f"CAPS field {key}: expected {n} finite numbers, got {get(key)!r}")
            return v

        kind, mechanism = get("kind"), get("mechanism")
        if kind not in ("cartesian", "joint"):
            raise CapsError(f"CAPS field kind: expected cartesian or joint, got {kind!r}")
        if mechanism not in MECHANISMS or (kind == "cartesian") != (mechanism == "pose"):
            raise CapsError(f"CAPS field mechanism: {mechanism!r} is not a {kind} mechanism this host knows "
                            f"({', '.join(MECHANISMS)})")
        axes = tuple(get("axes").split(","))
        expected = POSE_AXES if mechanism == "pose" else ("a", "b", "y", "z")
        if axes != expected:
            raise CapsError(f"CAPS field axes: a {mechanism} arm has axes {','.join(expected)}, got {get('axes')!r}")
        n = len(axes)
        dof = frozenset(x for x in get("dof").split(",") if x)
        if not dof <= set(POSE_AXES):
            raise CapsError(f"CAPS field dof: expected a subset of {','.join(POSE_AXES)}, got {get('dof')!r}")
        units = tuple(get("units").split(","))
        if len(units) != n or not set(units) <= {"deg", "mm"}:
            raise CapsError(f"CAPS field units: expected {n} of deg or mm, got {get('units')!r}")
        lower, upper = numbers("min", n, True), numbers("max", n, True)
        if any(lo >= hi for lo, hi in zip(lower, upper)):
            raise CapsError(f"CAPS fields min, max: each min must be below its max, got {get('min')} and {get('max')}")
        resolution, speed, accel = numbers("resolution", n), numbers("speed", n), numbers("accel", n, True)
        if min(resolution) <= 0 or min(speed) <= 0 or min(accel) <= 0:
            raise CapsError("CAPS fields resolution, speed, accel: expected positive numbers")
        try:
            queue = int(get("queue"))
        except ValueError:
            raise CapsError(f"CAPS field queue: expected a whole number, got {get('queue')!r}") from None
        centre = numbers("centre", 3) if mechanism != "pose" else (0.0, 0.0, 0.0)
        return cls(fields.get("arm", "?"), kind, mechanism, axes, units, dof, resolution, lower, upper, speed,
                   accel, queue, get("homing") == "1", centre)

    def to_caps(self, homed: bool) -> str:
        """The ``CAPS`` answer's payload for this arm (what a controller sends)."""
        def fmt(v) -> str:
            return ",".join("inf" if x == math.inf else "-inf" if x == -math.inf else f"{x:.9g}" for x in v)

        out = (f"arm={self.arm} kind={self.kind} mechanism={self.mechanism} axes={','.join(self.axes)} "
               f"units={','.join(self.units)} dof={','.join(a for a in POSE_AXES if a in self.dof)} "
               f"resolution={fmt(self.resolution)} min={fmt(self.lower)} max={fmt(self.upper)} "
               f"speed={fmt(self.speed)} accel={fmt(self.accel)} queue={self.queue} "
               f"homing={int(self.homing)} homed={int(homed)}")
        return out + (f" centre={fmt(self.centre_mm)}" if self.mechanism != "pose" else "")

    # ----- kinematics -------------------------------------------------------------------
    def hand(self, q) -> Transform:
        """``T_base_hand(q)``: for a cartesian arm the beam's pose itself; for ``gonio4``
        the stage's motion from its home (identity at q = 0)."""
        q = np.asarray(q, dtype=float)
        if self.mechanism == "pose":
            return Transform.from_rotvec_deg(q[:3], q[3:])
        a, b, y, z = q
        c = np.asarray(self.centre_mm, dtype=float)
        R = rotation_about(np.array([0.0, 0, 1]), math.radians(a)) @ rotation_about(np.array([0.0, 1, 0]),
                                                                                    math.radians(b))
        return Transform(R, c - R @ c + np.array([0.0, y, z]))

    def motion(self, q_from, q_to) -> Transform:
        """The base-frame delta ``D`` that going from ``q_from`` to ``q_to`` applies to the beam."""
        return self.hand(q_to) @ self.hand(q_from).inverse()

    def duration_s(self, q_from, q_to) -> float:
        """The move's time: each axis on its own trapezoid (speed, acceleration); the slowest."""
        d = np.abs(np.asarray(q_to, float) - np.asarray(q_from, float))
        v, a = np.asarray(self.speed), np.asarray(self.accel)
        cruise = d > v * v / a
        t = np.where(cruise, d / v + v / a, 2 * np.sqrt(d / a))
        return max(float(t.max()), 0.05)

    def free(self) -> np.ndarray:
        """Which axes a move may change: a cartesian arm's ``dof``; all of a joint arm's."""
        if self.mechanism == "pose":
            return np.array([a in self.dof for a in POSE_AXES])
        return np.ones(len(self.axes), dtype=bool)

    def outside(self, q) -> list[str]:
        """The axes of ``q`` beyond the soft limits, said with the limit."""
        out = []
        for name, unit_, v, lo, hi in zip(self.axes, self.units, q, self.lower, self.upper):
            if v < lo - LIMIT_SLACK or v > hi + LIMIT_SLACK:
                out.append(f"{name} {v:.3f} {unit_} (soft limits {lo:g} to {hi:g})")
        return out

    def solve(self, q_now, line_now: tuple[np.ndarray, np.ndarray],
              line_wanted: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, float, float]:
        """The position that brings the beam's line (base frame, ``(point, direction)``)
        from where it is at ``q_now`` as near as the arm can to ``line_wanted``.

        Only the free axes change; the soft limits bound them. Returns ``(q, angle_deg,
        offset_mm)``: the position and what is left between the line reached and the line
        wanted (angle, and distance of the reached line's point from the wanted line).
        """
        q_now = np.asarray(q_now, dtype=float)
        p0, d0 = np.asarray(line_now[0], float), unit(line_now[1])
        pw, dw = np.asarray(line_wanted[0], float), unit(line_wanted[1])
        free = self.free()

        def reached(x):
            q = q_now.copy()
            q[free] = x
            D = self.motion(q_now, q)
            return D.apply(p0), D.R @ d0

        def residual(x):
            p, d = reached(x)
            off = p - pw - ((p - pw) @ dw) * dw
            return np.concatenate([LEVER_MM * np.cross(d, dw), off])

        lo, hi = np.asarray(self.lower)[free], np.asarray(self.upper)[free]
        # From where the arm is (degrees and mm have like scales at the lever): small
        # moves converge in a few iterations.
        sol = least_squares(residual, np.clip(q_now[free], lo, hi), bounds=(lo, hi), xtol=1e-12, ftol=1e-12,
                            gtol=1e-12)
        q = q_now.copy()
        q[free] = sol.x
        p, d = reached(sol.x)
        angle = math.degrees(math.asin(min(1.0, float(np.linalg.norm(np.cross(d, dw))))))
        offset = float(np.linalg.norm(p - pw - ((p - pw) @ dw) * dw))
        return q, angle, offset


def free_model(arm: str, *, speed_deg_s: float = 5.0, speed_mm_s: float = 20.0) -> ArmModel:
    """An arm nothing is known of but that it moves as ``MOVE`` says (a version 2 controller):
    cartesian, every degree of freedom, no soft limits but the controller's own, the host's
    own speeds."""
    return ArmModel(arm, speed=(speed_deg_s,) * 3 + (speed_mm_s,) * 3)


@dataclass(frozen=True)
class ArmMove:
    """One step as an arm makes it.

    Attributes:
        arm: Its label.
        rotvec_deg, translation_mm: The base-frame delta (``MOVE``'s arguments).
        q_from, q_to: The position before and after (``MOVETO``'s ``FROM`` and target).
        duration_s: At the arm's speeds and accelerations.
        tol: ``MOVETO``'s ``TOL`` (deg, mm): how far from its ``FROM`` the arm may be
            when the step starts (a few resolutions and the protocol's text rounding).
        left_deg, left_mm: What the arm could not make of the planned step (its line).
    """

    arm: str
    rotvec_deg: np.ndarray
    translation_mm: np.ndarray
    q_from: np.ndarray
    q_to: np.ndarray
    duration_s: float
    tol: tuple[float, float] = (1e-3, 1e-3)
    left_deg: float = 0.0
    left_mm: float = 0.0


@dataclass(frozen=True)
class Realised:
    """A plan as the arms can make it: the moves, the axes they leave, the misalignment."""

    moves: tuple[ArmMove, ...]
    axes_after: dict[str, Axis]
    predicted: dict[str, float]
    exact: bool = True  # every step made as planned
    notes: tuple[str, ...] = field(default_factory=tuple)


EXACT_DEG, EXACT_MM = 1e-4, 1e-3  # a step made within these is made as planned


def realise(plan: Plan, T_cam_base: dict[str, Transform], models: dict[str, ArmModel],
            positions: dict[str, np.ndarray]) -> Realised:
    """Each of the plan's steps as its arm can make it, in order.

    A step's wanted line is its beam's current line moved by the step; the arm solves for
    the position nearest it (``ArmModel.solve``) and that position's real motion moves the
    beam on. An arm with every degree of freedom and no soft limit in the way makes the
    step's delta exactly, and that delta is sent unchanged.

    Args:
        plan: The planner's plan (camera frame).
        T_cam_base: Each moving arm's base pose in the camera frame.
        models: Each moving arm's model.
        positions: Each moving arm's position now (its controller's).

    Raises:
        LimitsError: a step would take an axis beyond its soft limits; no move is offered.
    """
    axes = {k: v for k, v in plan.axes_before.items()}
    q = {arm: np.asarray(p, float) for arm, p in positions.items()}
    moves, notes = [], []
    exact = True
    for step in plan.steps:
        arm, model, T_cb = step.beam, models[step.beam], T_cam_base[step.beam]
        rotvec, trans = step.in_base(T_cb)
        D_wanted = Transform.from_rotvec_deg(rotvec, trans)
        axis = axes[arm]
        T_bc = T_cb.inverse()
        line_now = (T_bc.apply(axis.midpoint_mm), T_bc.R @ axis.direction)
        line_wanted = (D_wanted.apply(line_now[0]), D_wanted.R @ line_now[1])
        q_from = q[arm]
        if model.mechanism == "pose" and model.free().all():
            T_to = D_wanted @ model.hand(q_from)
            q_to = np.concatenate([T_to.rotvec_deg, T_to.t])
            left_deg = left_mm = 0.0
            D = D_wanted
        else:
            q_to, left_deg, left_mm = model.solve(q_from, line_now, line_wanted)
            D = model.motion(q_from, q_to)
            rotvec, trans = D.rotvec_deg, D.t
        beyond = model.outside(q_to)
        if beyond or (left_deg > EXACT_DEG or left_mm > EXACT_MM) and _at_limit(model, q_to):
            what = beyond or [f"{n} at its soft limit" for n in _at_limit(model, q_to)]
            raise LimitsError(f"the move would take arm {arm} beyond its soft limits: {'; '.join(what)}")
        if left_deg > EXACT_DEG or left_mm > EXACT_MM:
            exact = False
            notes.append(f"arm {arm} cannot make the {step.kind} exactly: {left_deg:.3f} deg, "
                         f"{left_mm:.3f} mm left (its degrees of freedom: {','.join(sorted(model.dof))})")
        C = T_cb @ D @ T_bc
        axes[arm] = Axis(axis.label, C.apply(axis.points_mm), C.R @ axis.direction, axis.direction_sigma_deg,
                         axis.position_sigma_mm)
        moves.append(ArmMove(arm, np.asarray(rotvec, float), np.asarray(trans, float), q_from, q_to,
                             model.duration_s(q_from, q_to), guard_tolerance(model), left_deg, left_mm))
        q[arm] = q_to
    labels = list(axes)
    predicted = misalignment(axes[labels[0]], axes[labels[1]]) if len(labels) == 2 else dict(plan.predicted)
    return Realised(tuple(moves), axes, predicted, exact, tuple(notes))


def guard_tolerance(model: ArmModel) -> tuple[float, float]:
    """``MOVETO``'s ``TOL`` (deg, mm): three resolutions and the protocol's text rounding."""
    out = []
    for u in ("deg", "mm"):
        res = max((r for r, x in zip(model.resolution, model.units) if x == u), default=0.0)
        out.append(3 * res + 1e-5)
    return out[0], out[1]


def _at_limit(model: ArmModel, q) -> list[str]:
    free = model.free()
    return [name for name, v, lo, hi, f in zip(model.axes, q, model.lower, model.upper, free)
            if f and (abs(v - lo) <= 1e-6 * max(1.0, abs(lo)) or abs(v - hi) <= 1e-6 * max(1.0, abs(hi)))]
