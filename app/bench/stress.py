"""``trussalign bench --set stress``: the measurement on renders of what real stations see.

Each condition (dirt, glints, blur, low contrast, distractors, ...) is rendered at three
strengths on the station rig, a few random beam poses at each, and measured with the
beams' radius given and free. A beam is *found* or *not found*; a found beam is a *gross
error* when it is more than ``GROSS_DEG`` or ``GROSS_MM`` off the truth (the station would
act on it), and *covered* when its direction and axis errors are both within twice their
reported standard deviations. A beam reported not found is never an error; a confident
wrong axis is the worst one there is.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from app.bench.bound import Bound, information_bounds
from app.bench.scenes import Frame
from vision.geometry import angle_between_deg, distance_to_line, perpendicular_basis, rotation_about, unit
from vision.measure import ACCURACY_DEG, ACCURACY_MM, DARK_FRAME, FOUND_SIGMAS, Pipeline
from vision.results import short_reason
from vision.render import Beam, Lamp, Scene, Surface, render_radiance
from vision.rigs import Rig, misaligned_beam, station_rig
from vision.sensor import Optics, expose, store

GROSS_DEG, GROSS_MM = 0.5, 2.0  # found but this far off: the gross error
TARGET_FOUND, TARGET_COVERAGE = 0.95, 0.90
# A reported sigma is itself estimated, from the fit's residuals: at the fewest points a beam
# is fitted from (two stripes of ``StripeParams.min_points``, four unknowns: 12 degrees of
# freedom) it scatters by 1/sqrt(2 * 12), a fifth. Below its information bound by twice that
# (0.6 of it), it claims a precision no estimator could have.
BOUND_FLOOR = 0.6
ONE_FRAME = "one frame tells"  # the beams of conditions one frame can measure
INFORMED = "information allows"  # of those, the beams whose frame carries the information a found beam needs


@dataclass(frozen=True)
class Condition:
    """One condition of the stress set.

    Attributes:
        name: Row name.
        levels: Three strengths, in the unit of ``unit``.
        unit: What a level is.
        build: ``(rig, rng, level) -> (scene, truth beams, with a dark frame)``.
        one_frame: Whether one lit frame carries what the measurement needs. Not where the
            surface's albedo varies under the stripes (texture, dirt) and no dark frame is
            taken: refusing is right there, with a dark frame named as the remedy.
    """

    name: str
    levels: tuple[float, ...]
    unit: str
    build: Callable[[Rig, np.random.Generator, float], tuple[Scene, tuple[Beam, ...], bool]]
    one_frame: bool = True


def _poses(rig: Rig, rng: np.random.Generator, *, tilt_deg: float = 5.0, shift_mm: float = 15.0,
           **beam) -> tuple[Beam, ...]:
    return tuple(replace(misaligned_beam(rig, label, rng, max_tilt_deg=tilt_deg, max_shift_mm=shift_mm), **beam)
                 for label in rig.nominal)


def _surface(rng: np.random.Generator, **kw) -> Surface:
    return Surface(seed=int(rng.integers(1 << 30)), **kw)


def _textured(rig, rng, level):
    sf = lambda: _surface(rng, texture=level, texture_mm=rng.uniform(1, 4))  # noqa: E731
    beams = tuple(replace(b, surface=sf()) for b in _poses(rig, rng))
    return rig.scene(beams), beams, False


def _textured_in_room_light(rig, rng, level):
    """Textured beams in strong room light, where a station takes a dark frame."""
    sf = lambda: _surface(rng, texture=level, texture_mm=rng.uniform(1, 4))  # noqa: E731
    beams = tuple(replace(b, surface=sf()) for b in _poses(rig, rng))
    return rig.scene(beams, ambient=0.3), beams, True


def _dirty(rig, rng, level):
    sf = lambda: _surface(rng, texture=0.2, texture_mm=rng.uniform(1, 4), dirt=level,  # noqa: E731
                          dirt_mm=rng.uniform(3, 8), dirt_albedo=rng.uniform(0.05, 0.2))
    beams = tuple(replace(b, surface=sf()) for b in _poses(rig, rng))
    return rig.scene(beams), beams, False


def _lamp(rng) -> Lamp:
    """A room light above and in front of the beams, somewhere."""
    return Lamp(np.array([rng.uniform(-400, 400), rng.uniform(-800, -300), rng.uniform(-100, 300)]), power=0.2)


def _shiny(dark: bool):
    def build(rig, rng, level):
        sf = lambda: _surface(rng, specular=level, shininess=rng.uniform(30, 150))  # noqa: E731
        beams = tuple(replace(b, albedo=0.4, surface=sf()) for b in _poses(rig, rng))
        return replace(rig.scene(beams), lamps=(_lamp(rng),)), beams, dark
    return build


def _optics(field_name: str):
    """The plain scene with one of the lens' ``Optics`` fields set to the level."""
    def build(rig, rng, level):
        beams = _poses(rig, rng)
        return replace(rig.scene(beams), optics=Optics(**{field_name: level})), beams, False
    return build


def _low_contrast(dark: bool):
    def build(rig, rng, level):
        # About 150 grey levels of ambient light on the beams, the stripe ``level`` over it.
        beams = _poses(rig, rng)
        scene = rig.scene(beams, ambient=0.8)
        projectors = tuple(replace(p, power=level / 255 / (0.8 * 0.7)) for p in scene.projectors)
        return replace(scene, projectors=projectors), beams, dark
    return build


def _jpeg(rig, rng, level):
    beams = _poses(rig, rng)
    return replace(rig.scene(beams), sensor=replace(rig.sensor, jpeg_quality=int(level))), beams, False


def _crossing(rig: Rig, beam: Beam, k: int) -> np.ndarray:
    """Where the beam's axis crosses light plane ``k`` of the rig."""
    proj = rig.projectors[k]
    n = unit(proj.normal)
    return beam.centre_mm + (n @ (proj.position_mm - beam.centre_mm)) / (n @ beam.direction) * beam.direction


def _occluded(rig, rng, level):
    """A gripper finger (a rod ``level`` mm in radius) just in front of one stripe, across it."""
    beams = _poses(rig, rng)
    k = int(rng.integers(len(rig.projectors)))
    beam = next(b for b in beams if b.label == rig.labels[k])
    crossing = _crossing(rig, beam, k)
    ray = unit(crossing)
    e1, _ = perpendicular_basis(ray)
    # On the camera's ray to a point of the stripe's visible arc, 5-30 mm clear of the beam.
    target = crossing + beam.radius_mm * rng.uniform(-0.7, 0.7) * unit(np.cross(beam.direction, ray))
    centre = target - ray * (beam.radius_mm + level + rng.uniform(5, 30))
    direction = rotation_about(ray, rng.uniform(-1.2, 1.2)) @ e1
    finger = Beam("finger", centre, direction, level, 60.0, albedo=0.3)
    return rig.scene(beams + (finger,)), beams, False


def _distractor(rig, rng, level):
    """A thinner tube ``level`` mm behind one beam, about parallel to it, half beside it."""
    beams = _poses(rig, rng)
    beam = beams[int(rng.integers(len(beams)))]
    r = rng.uniform(8, 15)
    side = unit(np.cross(beam.direction, unit(beam.centre_mm))) * rng.choice([-1, 1])
    behind = unit(beam.centre_mm)
    centre = beam.centre_mm + behind * (beam.radius_mm + r + level) + side * rng.uniform(0.5, 1.2) * beam.radius_mm
    direction = rotation_about(unit(np.cross(beam.direction, side)), math.radians(rng.uniform(-4, 4))) @ beam.direction
    tube = Beam("tube", centre, direction, r, rig.beam_length_mm * 1.2, albedo=0.7)
    return rig.scene(beams + (tube,)), beams, False


def _parallel_tube(rig, rng, level):
    """A thinner tube parallel to one beam, ``level`` mm clear of it, beside it, in front of
    it or behind it as the camera sees it (offset sideways, so that the beam stays in view),
    across both of the beam's light planes or one: two cylinders the stripes may fit."""
    beams = _poses(rig, rng)
    beam = beams[int(rng.integers(len(beams)))]
    r = rng.uniform(8, 15)
    view = unit(beam.centre_mm)
    side = unit(np.cross(beam.direction, view)) * rng.choice([-1, 1])
    clear = beam.radius_mm + r + level
    beside = 1.2 * (beam.radius_mm + r)
    centre = beam.centre_mm + {"beside": side * clear, "in front": -view * clear + side * beside,
                               "behind": view * clear + side * beside}[str(rng.choice(["beside", "in front", "behind"]))]
    crossings = [_crossing(rig, beam, k) for k, label in enumerate(rig.labels) if label == beam.label]
    length = rig.beam_length_mm * 1.2
    if rng.random() < 0.5:  # across one of its planes only
        k = int(rng.integers(len(crossings)))
        centre = centre + (crossings[k] - beam.centre_mm) @ beam.direction * beam.direction
        length = 0.5 * float(np.linalg.norm(crossings[-1] - crossings[0]))
    tube = Beam("tube", centre, beam.direction, r, length, albedo=0.7)
    return rig.scene(beams + (tube,)), beams, False


def _bracket(rig, rng, level):
    """A bracket (a bar ``level`` mm in radius) on the beam's surface along it, across one
    of its stripes on the side the camera sees: the stripe runs over it, a bump in its arc."""
    beams = _poses(rig, rng)
    k = int(rng.integers(len(rig.projectors)))
    beam = next(b for b in beams if b.label == rig.labels[k])
    crossing = _crossing(rig, beam, k)
    d = unit(beam.direction)
    to_camera = unit(-crossing - (-crossing @ d) * d)
    across = unit(np.cross(d, to_camera))
    angle = rng.uniform(-1.0, 1.0)  # radians around the axis from the point nearest the camera
    out = math.cos(angle) * to_camera + math.sin(angle) * across
    centre = crossing + out * (beam.radius_mm + level) + d * rng.uniform(-15, 15)
    bar = Beam("bracket", centre, d, level, rng.uniform(40, 80), albedo=0.6)
    return rig.scene(beams + (bar,)), beams, False


def _bolts(rig, rng, level):
    """``level`` bolts (short rods about along the camera's depth) in the light planes near the beams."""
    beams = _poses(rig, rng)
    extra = []
    for _ in range(int(level)):
        k = int(rng.integers(len(rig.projectors)))
        beam = next(b for b in beams if b.label == rig.labels[k])
        crossing = _crossing(rig, beam, k)
        offset = rng.choice([-1, 1]) * rng.uniform(beam.radius_mm + 15, beam.radius_mm + 90)
        centre = crossing + np.array([rng.uniform(-3, 3), offset, rng.uniform(-20, 60)])
        tilt = rotation_about(unit(np.array([rng.normal(), rng.normal(), 0.0])), math.radians(rng.uniform(0, 30)))
        extra.append(Beam("bolt", centre, tilt @ np.array([0.0, 0.0, 1.0]), rng.uniform(4, 8), rng.uniform(15, 30),
                          albedo=0.7))
    return rig.scene(beams + tuple(extra)), beams, False


def _tilted(rig, rng, level):
    beams = _poses(rig, rng, tilt_deg=level, shift_mm=40.0)
    return rig.scene(beams), beams, False


def _mixed(rig, rng, level):
    sf = lambda: _surface(rng, texture=0.2, texture_mm=rng.uniform(1, 4), dirt=0.08,  # noqa: E731
                          dirt_mm=rng.uniform(3, 8), specular=level, shininess=rng.uniform(30, 150))
    beams = tuple(replace(b, albedo=0.5, surface=sf()) for b in _poses(rig, rng))
    scene = replace(rig.scene(beams), lamps=(_lamp(rng),), optics=Optics(blur_px=1.5, vignetting=0.3),
                    sensor=replace(rig.sensor, jpeg_quality=75))
    return scene, beams, False


CONDITIONS = (
    Condition("texture", (0.15, 0.25, 0.40), "albedo noise", _textured, one_frame=False),
    Condition("dirt", (0.05, 0.10, 0.15), "surface under blotches", _dirty, one_frame=False),
    Condition("glint", (1.0, 2.0, 4.0), "specular reflectance", _shiny(False)),
    Condition("glint+dark", (1.0, 2.0, 4.0), "specular reflectance", _shiny(True)),
    Condition("defocus", (1.0, 2.0, 3.0), "PSF sigma px", _optics("blur_px")),
    Condition("low contrast", (30, 20, 15), "stripe grey levels over 150", _low_contrast(False)),
    Condition("low contrast+dark", (30, 20, 15), "stripe grey levels over 150", _low_contrast(True)),
    Condition("over-exposure", (2.0, 4.0, 8.0), "exposure gain", _optics("gain")),
    Condition("vignetting", (0.3, 0.5, 0.7), "fall-off at the corners", _optics("vignetting")),
    Condition("jpeg", (90, 75, 50), "quality", _jpeg),
    Condition("occluder", (3.0, 5.0, 8.0), "finger radius mm", _occluded),
    Condition("distractor tube", (60.0, 30.0, 10.0), "gap behind the beam mm", _distractor),
    Condition("bolts", (2, 4, 6), "bolts in the planes", _bolts),
    Condition("tilt", (10.0, 15.0, 23.0), "max tilt deg (shift 40 mm)", _tilted),
    Condition("mixed", (1.0, 2.0, 3.0), "dirt, blur, JPEG, vignetting; specular", _mixed, one_frame=False),
    Condition("texture+dark", (0.15, 0.25, 0.40), "albedo noise, room light 0.3", _textured_in_room_light),
    Condition("parallel tube", (40.0, 15.0, 2.0), "gap to the beam mm", _parallel_tube),
    Condition("bracket", (3.0, 5.0, 8.0), "bar on the beam across a stripe, radius mm", _bracket),
)
RADII_MM = (12.0, 50.0)  # other beam radii, rendered plain


def stress_frames(rng: np.random.Generator, per_level: int, *, conditions=CONDITIONS) -> list[Frame]:
    """Render every condition at each of its levels, ``per_level`` random poses each."""
    rig = station_rig()
    frames = []
    for cond in conditions:
        for level in cond.levels:
            for _ in range(per_level):
                scene, beams, dark = cond.build(rig, rng, level)
                frames.append(_frame(cond.name, f"{level:g}", rig, scene, beams, dark, rng))
    for radius in RADII_MM:
        r_rig = replace(rig, beam_radius_mm=radius)
        for _ in range(per_level * 3):
            beams = _poses(r_rig, rng)
            frames.append(_frame(f"radius {radius:g} mm", "plain", r_rig, r_rig.scene(beams), beams, False, rng))
    return frames


def _frame(name: str, variant: str, rig: Rig, scene: Scene, beams: tuple[Beam, ...], dark: bool,
           rng: np.random.Generator) -> Frame:
    """A frame of a scene (and its dark frame), with each beam's information bound: as
    ``render`` exposes them, from the noise-free renders the bound is read from."""
    radiance, dark_radiance = render_radiance(scene), render_radiance(scene, frozenset())
    image = store(expose(radiance, scene.sensor, rng), scene.sensor)
    dark_img = store(expose(dark_radiance, scene.sensor, rng), scene.sensor) if dark else None
    bounds = {b.label: information_bounds(b, rig.calibration, scene.sensor, radiance, dark_radiance,
                                          tuple(o for o in scene.beams if o.label != b.label)) for b in beams}
    return Frame(name, variant, rig, beams, image, dark_img, bounds)


def informative(bound: Bound) -> bool:
    """Whether a frame carries what a found beam needs: its information bound within the
    pipeline's own limit for a found beam (the accuracy at ``FOUND_SIGMAS`` of a scatter,
    the bound's kind of error)."""
    return FOUND_SIGMAS * bound.direction_deg <= ACCURACY_DEG and FOUND_SIGMAS * bound.position_mm <= ACCURACY_MM


@dataclass
class StressRow:
    """What one condition gave, with the radius given or free."""

    name: str
    found: int = 0
    total: int = 0
    gross: int = 0
    covered: int = 0
    beyond4: int = 0
    below_bound: int = 0  # found with a sigma below ``BOUND_FLOOR`` of the information bound
    to_bound: list[float] = field(default_factory=list)  # each found beam's sigma over its bound (the lesser)
    unremedied: int = 0  # refusals that need a dark frame and do not name one
    angle: list[float] = field(default_factory=list)
    axis: list[float] = field(default_factory=list)
    reasons: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class BeamOutcome:
    """One beam of one frame, measured: its errors against the truth and in sigmas."""

    found: bool
    reason: str | None = None
    angle_deg: float = math.nan
    axis_mm: float = math.nan
    angle_sigmas: float = math.nan
    axis_sigmas: float = math.nan
    sigma_deg: float = math.nan  # the reported sigmas
    sigma_mm: float = math.nan

    @property
    def gross(self) -> bool:
        return self.found and (self.angle_deg > GROSS_DEG or self.axis_mm > GROSS_MM)


def outcomes(frame: Frame, radius_given: bool) -> list[BeamOutcome]:
    """Measure a frame and compare each true beam with what was reported for it.

    The axis error is the largest distance of the reported axis points from the true axis;
    its sigma the largest of the beam's ``axis_points_sigma_mm`` (the one the measurement
    itself is judged by).
    """
    pipeline = Pipeline(frame.rig.calibration, radius_mm=frame.rig.beam_radius_mm if radius_given else None)
    m = pipeline.measure(frame.image, frame.dark)
    out = []
    for truth in frame.beams:
        got = m.beam(truth.label)
        if not got.found:
            out.append(BeamOutcome(False, got.reason))
            continue
        angle = angle_between_deg(truth.direction, got.direction)
        axis = float(distance_to_line(np.asarray(got.axis_points_mm), truth.centre_mm, truth.direction).max())
        sigma_axis = float(got.axis_points_sigma_mm.max())
        out.append(BeamOutcome(True, None, angle, axis, angle / max(got.direction_sigma_deg, 1e-12),
                               axis / max(sigma_axis, 1e-12), got.direction_sigma_deg, sigma_axis))
    return out


def evaluate_stress(frames: list[Frame]) -> dict[bool, list[StressRow]]:
    """Rows per condition (and one for the whole set), radius given (True) and free (False)."""
    result = {}
    one_frame = {c.name: c.one_frame for c in CONDITIONS}
    for given in (True, False):
        rows: dict[str, StressRow] = {}
        for frame in frames:
            alone = one_frame.get(frame.set_name, True) or frame.dark is not None
            for truth, o in zip(frame.beams, outcomes(frame, given)):
                bound = None if frame.bounds is None else frame.bounds[truth.label][given]
                allows = alone and bound is not None and informative(bound)
                keys = (frame.set_name, "all") + ((ONE_FRAME,) if alone else ()) + ((INFORMED,) if allows else ())
                for key in keys:
                    row = rows.setdefault(key, StressRow(key))
                    row.total += 1
                    if not o.found:
                        why = short_reason(o.reason or "")
                        row.reasons[why] = row.reasons.get(why, 0) + 1
                        row.unremedied += not alone and DARK_FRAME not in (o.reason or "")
                        continue
                    row.found += 1
                    row.gross += o.gross
                    row.angle.append(o.angle_deg)
                    row.axis.append(o.axis_mm)
                    worst = max(o.angle_sigmas, o.axis_sigmas)
                    row.covered += worst <= 2
                    row.beyond4 += worst > 4
                    if bound is not None:
                        ratio = min(o.sigma_deg / bound.direction_deg, o.sigma_mm / bound.position_mm)
                        row.to_bound.append(ratio)
                        row.below_bound += ratio < BOUND_FLOOR
        result[given] = list(rows.values())
    return result


def format_stress(result: dict[bool, list[StressRow]]) -> tuple[str, bool]:
    """The tables, the targets' verdicts, and whether every target is met."""
    out, ok = [], True
    for given, rows in result.items():
        out += ["", f"radius {'given' if given else 'free'}:",
                "condition            found    gross   deg mean   deg max   mm mean   mm max   in 2 sigma   beyond 4"]
        out.append("-" * len(out[-1]))
        for r in sorted(rows, key=lambda r: (r.name == "all", r.name in (ONE_FRAME, INFORMED), r.name == INFORMED)):
            f = lambda v, how, d: "-" if not v else f"{getattr(np, how)(v):.{d}f}"  # noqa: E731
            cov = f"{r.covered}/{r.found}" if r.found else "-"
            out.append(f"{r.name:<19} {r.found:>3}/{r.total:<4} {r.gross:>5}   {f(r.angle, 'mean', 4):>8}  "
                       f"{f(r.angle, 'max', 4):>8}  {f(r.axis, 'mean', 3):>8} {f(r.axis, 'max', 3):>8}   "
                       f"{cov:>10}   {r.beyond4:>8}")
        total = next(r for r in rows if r.name == "all")
        informed = next((r for r in rows if r.name == INFORMED), StressRow(INFORMED))
        checks = [("no gross error", total.gross == 0, f"{total.gross} gross")]
        if given:
            checks += [(f"found >= {100 * TARGET_FOUND:.0f} % where the information allows",
                        informed.total > 0 and informed.found >= TARGET_FOUND * informed.total,
                        f"{100 * informed.found / max(informed.total, 1):.1f} %"),

                       (f"found within {ACCURACY_DEG} deg and {ACCURACY_MM} mm",
                        max(total.angle, default=0) <= ACCURACY_DEG and max(total.axis, default=0) <= ACCURACY_MM,
                        f"max {max(total.angle, default=0):.3f} deg, {max(total.axis, default=0):.3f} mm")]
        checks += [("elsewhere, every refusal names a dark frame", total.unremedied == 0, f"{total.unremedied} do not"),
                   (f"2-sigma coverage >= {100 * TARGET_COVERAGE:.0f} %",
                    total.covered >= TARGET_COVERAGE * max(total.found, 1),
                    f"{100 * total.covered / max(total.found, 1):.1f} %"),
                   ("none beyond 4 sigma", total.beyond4 == 0, f"{total.beyond4} beyond"),
                   (f"no sigma below {BOUND_FLOOR:g} of its information bound", total.below_bound == 0,
                    f"{total.below_bound} below, least {min(total.to_bound, default=math.nan):.2f} of it")]
        for what, met, figure in checks:
            out.append(f"  {what:<45} {figure:<28} {'met' if met else 'NOT MET'}")
            ok &= met
        alone = next((r for r in rows if r.name == ONE_FRAME), None)
        if given and alone is not None:  # a figure, not a target: the target is on the information's row
            out.append(f"  (found where one frame tells, the information there or not: "
                       f"{alone.found}/{alone.total}, {100 * alone.found / max(alone.total, 1):.1f} %)")
        reasons = {}
        for r in rows:
            if r.name not in ("all", ONE_FRAME, INFORMED):
                for why, n in r.reasons.items():
                    reasons.setdefault(why, []).append(f"{r.name} {n}")
        for why, where in sorted(reasons.items()):
            out.append(f"  not found, {why}: {', '.join(where)}")
    return "\n".join(out), ok


def stress_bench(seed: int, per_level: int = 2) -> tuple[str, bool]:
    frames = stress_frames(np.random.default_rng(seed), per_level)
    beams = sum(len(f.beams) for f in frames)
    head = [f"stress set: {len(frames)} frames ({beams} beams), station rig 1280x1024, seed {seed}; "
            f"{len(CONDITIONS)} conditions at three strengths, {per_level} poses each, and radii "
            f"{', '.join(f'{r:g}' for r in RADII_MM)} mm. Gross: found but more than {GROSS_DEG} deg or "
            f"{GROSS_MM} mm off. In 2 sigma: both errors within twice their reported sigmas. One frame tells: every "
            f"beam but those of {', '.join(c.name for c in CONDITIONS if not c.one_frame)} without a dark frame "
            "(an albedo under the stripes that one lit frame cannot tell from their light; refused, a dark frame named). "
            f"Information allows: of those, the beams whose information bound (the least sigmas any estimator of the "
            f"stripes' positions could reach on that frame's noise-free light and its noise: app/bench/bound.py) is "
            f"within the accuracy at {FOUND_SIGMAS:g} sigmas ({ACCURACY_DEG / FOUND_SIGMAS:.4f} deg, "
            f"{ACCURACY_MM / FOUND_SIGMAS:.3f} mm): where it is not, no "
            "estimator could find the beam right (brighter stripes would).",
            "levels: " + "; ".join(f"{c.name} {'/'.join(f'{v:g}' for v in c.levels)} ({c.unit})" for c in CONDITIONS)]
    table, ok = format_stress(evaluate_stress(frames))
    return "\n".join(head) + "\n" + table, ok
