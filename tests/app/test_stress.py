"""The measurement on every condition of the stress set (dirt, glints, blur, distractors,
...), rendered here with other seeds than the bench's. The truth is the rendered beams;
the limits are the issue's targets."""

from __future__ import annotations

import functools
import re
from dataclasses import replace

import numpy as np
import pytest

from app.bench.stress import CONDITIONS, GROSS_DEG, GROSS_MM, RADII_MM, outcomes
from app.bench.scenes import Frame
from vision.measure import ACCURACY_DEG, ACCURACY_MM, DARK_FRAME, FOUND_SIGMAS
from vision.render import render
from vision.rigs import station_rig

# Conditions the station must measure, not only refuse: the issue found them sound, or
# this issue made them so. (Glints with a dark frame are not always: where the room's own
# glint crosses a stripe, the dark frame's view of the albedo varies too, and where the
# projector's skews the profiles, the bound that skew sets refuses them.)
MUST_MEASURE = {"vignetting", "jpeg", "tilt", "over-exposure", "distractor tube", "bolts", "texture+dark"}


@functools.cache
def _strongest(index: int) -> Frame:
    """Condition ``index`` at its strongest level on the station rig, rendered once per run."""
    cond = CONDITIONS[index]
    return _frame(cond, station_rig(), cond.levels[-1], 9100 + index)


def _frame(cond, rig, level, seed) -> Frame:
    rng = np.random.default_rng(seed)
    scene, beams, dark = cond.build(rig, rng, level)
    return Frame(cond.name, f"{level:g}", rig, beams, render(scene, rng),
                 render(scene, rng, lit=frozenset()) if dark else None)


@pytest.mark.slow
@pytest.mark.parametrize("given", [True, False], ids=["radius given", "radius free"])
@pytest.mark.parametrize("cond", CONDITIONS, ids=[c.name for c in CONDITIONS])
def test_each_condition_is_measured_right_or_refused_with_a_reason(cond, given):
    """At its strongest level: never a confident wrong axis, and radius given a found beam
    within the accuracy; a reason whenever a beam is not found; the errors within four of
    their own sigmas (none beyond, the issue's target)."""
    frame = _strongest(CONDITIONS.index(cond))
    for truth, o in zip(frame.beams, outcomes(frame, given)):
        where = (cond.name, truth.label, "radius given" if given else "radius free")
        if not o.found:
            assert o.reason, where
            assert not (given and cond.name in MUST_MEASURE), (where, o.reason)
            # Each refusal names its remedy: a dark frame where one lit frame cannot tell the
            # albedo from the light; the radius only where it was not given.
            assert cond.one_frame or frame.dark is not None or DARK_FRAME in o.reason, (where, o.reason)
            assert not given or "give the beams' radius" not in o.reason, (where, o.reason)
            continue
        assert o.angle_deg <= GROSS_DEG and o.axis_mm <= GROSS_MM, (where, o)
        assert o.angle_sigmas <= 4 and o.axis_sigmas <= 4, (where, o)
        if given:  # a beam reported found is right
            assert o.angle_deg <= ACCURACY_DEG and o.axis_mm <= ACCURACY_MM, (where, o)


@pytest.mark.slow
@pytest.mark.parametrize("radius_mm", RADII_MM)
def test_other_radii_are_measured(station, radius_mm):
    rig = replace(station, beam_radius_mm=radius_mm)
    rng = np.random.default_rng(int(radius_mm))
    beams = tuple(replace(rig.beam(lab), radius_mm=radius_mm) for lab in rig.nominal)
    frame = Frame("radius", "plain", rig, beams, render(rig.scene(beams), rng), None)
    for o in outcomes(frame, True):
        assert o.found and o.angle_deg <= ACCURACY_DEG and o.axis_mm <= ACCURACY_MM, o


def _nominal_frame(rig, extra=(), *, surface=None, lamps=(), seed=0):
    beams = tuple(replace(rig.beam(lab), surface=surface, albedo=0.4 if surface else 0.8) for lab in rig.nominal)
    scene = replace(rig.scene(beams + tuple(extra)), lamps=lamps)
    return Frame("case", "", rig, beams, render(scene, np.random.default_rng(seed)), None)


def test_a_stripe_broken_by_a_rod_in_front_is_joined(station):
    """A 2 mm rod just in front of beam L cuts plane L1's stripe in two: both pieces are
    measured, as one stripe."""
    from vision.geometry import unit
    from vision.measure import Pipeline
    from vision.render import Beam

    centre, direction = station.nominal["L"]
    crossing = centre + (station.projectors[0].position_mm[0] - centre[0]) * direction
    ray = unit(crossing)
    rod = Beam("rod", crossing - ray * (25.0 + 2.0 + 10.0), np.array([1.0, 0.3, 0.0]), 2.0, 60.0, albedo=0.3)
    frame = _nominal_frame(station, (rod,))
    m = Pipeline(station.calibration, radius_mm=25.0).measure(frame.image)
    beam = m.beam("L")
    [o_l, _] = outcomes(frame, True)
    assert beam.found and o_l.angle_deg <= ACCURACY_DEG and o_l.axis_mm <= ACCURACY_MM, (beam.reason, o_l)
    stripe = next(p for p in beam.stripes if p.plane.name == "L1")
    rod_v = station.camera.project(rod.centre_mm[None])[0][1]
    v = stripe.centre_px[:, 1]
    assert v.min() < rod_v - 10 and v.max() > rod_v + 10  # the stripe on both sides of the rod


def test_a_glint_along_the_beam_through_its_stripes_is_not_a_stripe(station):
    """Shiny aluminium, a lamp beside the camera: a highlight runs along each beam, through
    both of its stripes, brighter than they are; no dark frame. No beam is measured on the
    highlight: each is found and right, or refused as too uncertain (the stripes' own glint
    skews their profiles), naming the remedies."""
    from vision.render import Lamp, Surface

    frame = _nominal_frame(station, surface=Surface(specular=3.0, shininess=100.0),
                           lamps=(Lamp(np.array([0.0, -150.0, 0.0]), power=0.3),))
    for truth, o in zip(frame.beams, outcomes(frame, True)):
        if o.found:
            assert o.angle_deg <= ACCURACY_DEG and o.axis_mm <= ACCURACY_MM, (truth.label, o)
        else:
            assert o.reason.startswith("too uncertain") and DARK_FRAME in o.reason, (truth.label, o.reason)


@pytest.mark.parametrize("given", [True, False], ids=["radius given", "radius free"])
def test_stripes_too_faint_for_one_frame_are_refused_as_such(given):
    """Stripes 15 grey levels over 150 of room light (the stress set's faintest): what the
    stripes' own scatter says (the sensor's noise, correlated where neighbouring profiles
    share pixels) is past the found bounds. The refusal says so with that figure, and names
    brighter stripes first; the dark frame it names stays (a lit-only frame's scatter may
    be texture), and a frame with one taken is not sent for another."""
    from vision.measure import BRIGHTEN, Pipeline

    for dark_taken in (False, True):
        cond = next(c for c in CONDITIONS if c.name == ("low contrast+dark" if dark_taken else "low contrast"))
        frame = _strongest(CONDITIONS.index(cond))
        m = Pipeline(frame.rig.calibration, radius_mm=25.0 if given else None).measure(frame.image, frame.dark)
        faint = [b for b in m.beams if b.fit is not None and not b.found]
        assert faint, [b.reason for b in m.beams]
        for b in faint:
            said = re.search(r"own scatter alone gives ([0-9.]+) deg and ([0-9.]+) mm", b.reason)
            assert said and BRIGHTEN in b.reason, b.reason
            assert float(said[1]) == pytest.approx(b.fit.scatter_direction_sigma_deg, abs=5e-4)
            assert FOUND_SIGMAS * float(said[1]) > ACCURACY_DEG or FOUND_SIGMAS * float(said[2]) > ACCURACY_MM, b.reason
            assert (DARK_FRAME in b.reason) != dark_taken, b.reason
            assert ("give the beams' radius" in b.reason) != given, b.reason


def _reddish(bgr: np.ndarray) -> np.ndarray:
    """Pixels of the rejected colour, or blends of it with the grey frame (anti-aliasing):
    red at least twice green and blue (the beams' own colours are not)."""
    b, g, r = (bgr[..., k].astype(int) for k in range(3))
    return (r > 80) & (r > 2 * g) & (r > 2 * b)


def test_the_annotated_image_shows_a_rejected_beam_and_why(station):
    """A beam refused (here: any sigma is too much) is drawn in its own colour, with its
    fitted cylinder and the reason, so the operator sees why it has no axis."""
    from app.annotate import annotate
    from vision.measure import Pipeline

    frame = _nominal_frame(station)
    m = Pipeline(station.calibration, radius_mm=25.0, accuracy_deg=1e-9).measure(frame.image)
    assert all(not b.found and b.reason.startswith("too uncertain to act on") and b.fit is not None for b in m.beams)
    out = annotate(frame.image, m, station.camera)
    red = _reddish(out)
    # The rejected cylinders' limbs: red along the beams' silhouettes, not only the labels.
    for truth in frame.beams:
        limb = truth.centre_mm + np.array([0.0, -truth.radius_mm, 0.0])
        u, v = station.camera.project(limb[None])[0]
        window = red[int(v) - 6:int(v) + 7, int(u) - 30:int(u) + 30]
        assert window.any(), truth.label
    good = annotate(frame.image, Pipeline(station.calibration, radius_mm=25.0).measure(frame.image), station.camera)
    assert not _reddish(good).any()
