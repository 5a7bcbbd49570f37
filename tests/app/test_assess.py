"""The loop's decisions, each on its own: windows built by hand, truths from their
definitions (a mean, a variance, a tolerance and its margin), no loop, lock or thread."""

import math

import numpy as np
import pytest

from app import assess
from app.proposals import Proposal, drift
from vision.geometry import Axis, angle_between_deg
from vision.planner import Plan, Tolerance
from vision.positioner import ArmMove, free_model

TOL = Tolerance(0.05, 0.1)


def beam(label, centre, direction=(1.0, 0.0, 0.0), *, sigma_deg=0.0, sigma_mm=0.0, half_mm=100.0):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    c = np.asarray(centre, float)
    return Axis(label, np.array([c - half_mm * d, c + half_mm * d]), d, sigma_deg, sigma_mm)


def window(n=4, *, shift_mm=0.0, sigma_deg=0.0, sigma_mm=0.0, gap_mm=5.0):
    """n frames of L and K, L's points alternately ``shift_mm`` along y either side of its place."""
    out = []
    for i in range(n):
        dy = shift_mm * (1 if i % 2 == 0 else -1)
        out.append({"L": beam("L", (-250, gap_mm + dy, 500), sigma_deg=sigma_deg, sigma_mm=sigma_mm),
                    "K": beam("K", (250, 0, 500), sigma_deg=sigma_deg, sigma_mm=sigma_mm)})
    return out


def test_the_average_is_the_mean_and_its_sigma_the_larger_of_scatter_and_fit_over_root_n():
    w = window(4, shift_mm=0.3, sigma_deg=0.02, sigma_mm=0.1)
    mean, sigma = assess.average(w)
    assert np.allclose(mean["L"].points_mm[:, 1], 5.0)  # +0.3 and -0.3 twice: the mean is the place
    # Position: the scatter (0.3 mm, the population's standard deviation) beats the fit's 0.1 mm.
    assert sigma["L"][1] == pytest.approx(0.3 / 2)
    # Direction: no scatter, so the fit's own 0.02 deg over sqrt(4).
    assert sigma["L"][0] == pytest.approx(0.02 / 2)
    assert sigma["K"] == pytest.approx((0.01, 0.05))


def test_a_frame_has_moved_beyond_four_sigmas_and_the_floors():
    w = window(4)  # no scatter, no fit sigma: only the floors stand
    still = {"L": beam("L", (-250, 5 + 0.9 * assess.MOVED_FLOOR_MM, 500)), "K": w[0]["K"]}
    shifted = {"L": beam("L", (-250, 5 + 1.1 * assess.MOVED_FLOOR_MM, 500)), "K": w[0]["K"]}
    assert not assess.moved(w, still) and assess.moved(w, shifted)
    tilt = math.radians(1.1 * assess.MOVED_FLOOR_DEG)
    turned = {"L": beam("L", (-250, 5, 500), (math.cos(tilt), math.sin(tilt), 0), half_mm=1e-3), "K": w[0]["K"]}
    assert assess.moved(w, turned)
    # With a fit sigma of 0.1 mm a 0.3 mm jump is noise (4 x 0.1 x sqrt(1 + 1/4) + 0.05 = 0.50 mm), 0.6 mm is not.
    noisy = window(4, sigma_mm=0.1)
    assert not assess.moved(noisy, {"L": beam("L", (-250, 5.3, 500), sigma_mm=0.1), "K": noisy[0]["K"]})
    assert assess.moved(noisy, {"L": beam("L", (-250, 5.6, 500), sigma_mm=0.1), "K": noisy[0]["K"]})
    assert assess.moved(w, {"L": w[0]["L"], "X": w[0]["K"]})  # another beam


def test_the_assessment_adds_the_calibrations_own_sigma_in_quadrature():
    w = window(4, sigma_deg=0.02, sigma_mm=0.1)
    bare = assess.assess(w)
    cal = {"angle_deg": 0.03, "offset_mm": 0.04}
    with_cal = assess.assess(w, cal)
    assert bare.misalignment["offset_mm"] == pytest.approx(5.0)
    assert bare.misalignment["angle_deg"] == pytest.approx(0.0, abs=1e-9)
    for key in cal:
        assert with_cal.uncertainty[key] == pytest.approx(math.hypot(bare.uncertainty[key], cal[key]))
        assert with_cal.frame_sigma[key] == pytest.approx(math.hypot(bare.frame_sigma[key], cal[key]))
    # One frame's angle sigma: both beams' 0.02 deg in quadrature; the mean's: that over sqrt(4).
    assert bare.frame_sigma["angle_deg"] == pytest.approx(math.hypot(0.02, 0.02))
    assert bare.uncertainty["angle_deg"] == pytest.approx(math.hypot(0.02, 0.02) / 2)


def test_too_uncertain_beyond_twice_the_tolerances_and_the_refusal_names_its_remedies():
    # One beam's frame sigma s gives a misalignment's angle sigma s * sqrt(2); the beams short
    # and side by side, so that the angle's error carries nothing into the offset's.
    def frames(sigma_deg):
        return [{lab: beam(lab, (0, 0, 500), sigma_deg=sigma_deg, half_mm=1.0) for lab in "LK"}] * 4

    limit = assess.UNCERTAIN_TOLERANCES * TOL.angle_deg / math.sqrt(2)
    just, over = assess.assess(frames(0.99 * limit)), assess.assess(frames(1.01 * limit))
    assert assess.too_uncertain(just, TOL) == ""
    why = assess.too_uncertain(over, TOL, {"angle_deg": 0.01, "offset_mm": 0.02})
    assert why.startswith(assess.UNCERTAIN)
    assert "the calibration alone 0.010 deg" in why
    for remedy in ("clean the beams", "dark frame", "calibrate again", "widen the tolerances"):
        assert remedy in why


def test_aligned_holds_within_half_a_tolerance_beyond_it_or_three_sigmas():
    def at(offset_mm, sigma_mm=0.0):
        w = window(1, gap_mm=offset_mm, sigma_mm=sigma_mm)
        return assess.assess(w)

    assert assess.still_aligned(at(1.45 * TOL.offset_mm), TOL)
    assert not assess.still_aligned(at(1.55 * TOL.offset_mm), TOL)
    # A noisy measurement holds further: 3 x its combined sigma beyond the tolerance.
    noisy = at(1.9 * TOL.offset_mm, sigma_mm=0.2)
    s = math.hypot(noisy.uncertainty["offset_mm"], noisy.frame_sigma["offset_mm"])
    assert 3 * s > 0.9 * TOL.offset_mm and assess.still_aligned(noisy, TOL)


def test_the_verdict_allows_the_actuation_error_and_three_sigmas():
    before = {"angle_deg": 2.0, "offset_mm": 10.0}
    predicted = {"angle_deg": 0.0, "offset_mm": 0.0}
    zero = {"angle_deg": 0.0, "offset_mm": 0.0}
    sig = {"angle_deg": 0.01, "offset_mm": 0.02}
    lever, act = 200.0, 0.08
    allowed_angle = act * 2.0 + 3 * math.hypot(0.01, 0.0) + 0.01
    allowed_offset = act * (10.0 + lever * math.radians(2.0)) + 3 * math.hypot(0.02, 0.0) + 0.05

    def judge(angle, offset):
        return assess.verdict(before=before, predicted=predicted, measured={"angle_deg": angle, "offset_mm": offset},
                              uncertainty=sig, frame_sigma=zero, lever_mm=lever, actuation_tolerance=act)

    ok = judge(0.99 * allowed_angle, 0.99 * allowed_offset)
    assert not ok["surprise"] and ok["surprise_beyond"]["angle_deg"] == pytest.approx(allowed_angle)
    assert ok["surprise_beyond"]["offset_mm"] == pytest.approx(allowed_offset)
    assert judge(1.01 * allowed_angle, 0.0)["surprise"] and judge(0.0, 1.01 * allowed_offset)["surprise"]


def test_the_lever_is_half_the_longest_span():
    assert assess.lever_mm({"L": beam("L", (0, 0, 500), half_mm=80), "K": beam("K", (0, 0, 500), half_mm=120)}) \
        == pytest.approx(120)


def test_drift_names_the_arm_and_the_axis_that_is_off():
    model = free_model("L")
    q_from = np.zeros(len(model.axes))
    move = ArmMove("L", np.zeros(3), np.array([1.0, 0, 0]), q_from, q_from, 0.1, tol=(0.05, 0.1))
    w = window(1)
    p = Proposal("p1", 1, Plan("hold", (), {}, axes_after=w[0], axes_before=w[0]), (move,), {}, {}, {}, 0.0)
    assert drift(p, {"L": q_from.copy()}, {"L": model}) == ""
    off = q_from.copy()
    k = model.units.index("mm")
    off[k] = 0.2
    why = drift(p, {"L": off}, {"L": model})
    assert why.startswith("arm L is not where the proposal found it") and model.axes[k] in why and "0.200 mm" in why


def test_a_turned_beam_is_measured_as_turned():
    # Independent truth for the averaged direction: two frames either side of a known tilt.
    t = math.radians(0.2)
    a = {"L": beam("L", (0, 0, 500), (math.cos(t), math.sin(t), 0)), "K": beam("K", (0, 0, 500))}
    b = {"L": beam("L", (0, 0, 500), (math.cos(-t), math.sin(-t), 0)), "K": beam("K", (0, 0, 500))}
    mean, sigma = assess.average([a, b])
    assert angle_between_deg(mean["L"].direction, [1, 0, 0]) == pytest.approx(0.0, abs=1e-9)
    assert sigma["L"][0] == pytest.approx(math.degrees(math.sin(t)) / math.sqrt(2), rel=1e-3)


def test_the_frame_limit_allows_for_the_cameras_own_making_time_within_bounds():
    # A real camera (making nothing): the configured age; a render of 2 s: 2 s more.
    assert assess.frame_limit_s(1.5, 0.0, first=False, suspended=False) == 1.5
    assert assess.frame_limit_s(1.5, 2.0, first=False, suspended=False) == pytest.approx(3.5)
    # A render that never ends is a lost camera too: its allowance is capped.
    assert assess.frame_limit_s(1.5, 1e6, first=False, suspended=False) == pytest.approx(1.5 + assess.SLOW_CAMERA_S)
    assert assess.frame_limit_s(1.5, 0.0, first=True, suspended=False) == assess.FIRST_FRAME_S
    assert assess.frame_limit_s(1.5, 0.0, first=False, suspended=True) == assess.SUSPENDED_FRAME_S
    assert assess.frame_limit_s(1.5, -3.0, first=False, suspended=False) == 1.5  # a clock's hiccup gives nothing
