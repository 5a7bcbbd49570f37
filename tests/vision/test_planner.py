"""Planner: the steps, applied by independent kinematics (OpenCV's Rodrigues), leave the
axes colinear; the modes keep their promises; splitting and workspace refusal."""

import math

import cv2
import numpy as np
import pytest

from vision.geometry import Axis, Transform, angle_between_deg, distance_to_line, unit
from vision.planner import Limits, PlanError, axes_from_measurement, in_camera_words, misalignment, plan


def _axis(label, centre, direction, half=85.0):
    d = unit(np.asarray(direction, float))
    c = np.asarray(centre, float)
    return Axis(label, np.array([c - half * d, c + half * d]), d)


def _apply(step, points, direction):
    """Independent kinematics: Rodrigues' rotation about a line, or a translation."""
    if step["kind"] == "rotate":
        R, _ = cv2.Rodrigues(np.asarray(step["axis_direction"]) * math.radians(step["angle_deg"]))
        p0 = np.asarray(step["axis_point"])
        return (points - p0) @ R.T + p0, R @ direction
    return points + np.asarray(step["vector_mm"]), direction


def _final(axes, steps):
    state = {k: (a.points_mm.copy(), a.direction.copy()) for k, a in axes.items()}
    for s in steps:
        state[s["cylinder"]] = _apply(s, *state[s["cylinder"]])
    return state


@pytest.fixture
def axes():
    rng = np.random.default_rng(0)
    L = _axis("L", [-235, 4, 530], [1, 0.07, -0.05] + 0.01 * rng.standard_normal(3))
    K = _axis("K", [235, -9, 515], [1, -0.04, 0.08])
    return {"L": L, "K": K}


def _colinear(state, tol):
    (pa, da), (pb, db) = state["L"], state["K"]
    assert math.radians(angle_between_deg(da, db)) < tol
    assert distance_to_line(pa, pb[0], db).max() < tol
    assert distance_to_line(pb, pa[0], da).max() < tol


def test_reference_mode_is_colinear_and_parallel_to_the_reference(axes):
    r = np.array([1.0, 0, 0])
    result = plan(axes, mode="reference", reference=r, limits=Limits(max_step_deg=100, max_step_mm=1000))
    steps = result.to_json()["steps"]
    kinds = [(s["cylinder"], s["kind"]) for s in steps]
    assert kinds == [("L", "rotate"), ("K", "rotate"), ("L", "translate"), ("K", "translate")]
    state = _final(axes, steps)
    _colinear(state, 1e-4)  # JSON rounding: 6 decimals on angles, 9 on directions
    exact = _final(axes, [_exact(s) for s in result.steps])
    _colinear(exact, 1e-9)
    for _, d in exact.values():
        assert math.radians(angle_between_deg(d, r)) < 1e-9
    # The 1988 rotation axis G is perpendicular to the beam and the reference.
    g = np.asarray(result.steps[0].axis_direction)
    assert abs(g @ axes["L"].direction) < 1e-12 and abs(g @ r) < 1e-12
    assert result.predicted["angle_deg"] < 1e-9 and result.predicted["offset_mm"] < 1e-9


def _exact(step):
    if step.kind == "rotate":
        return {"cylinder": step.beam, "kind": "rotate", "axis_point": step.axis_point_mm,
                "axis_direction": step.axis_direction, "angle_deg": step.angle_deg}
    return {"cylinder": step.beam, "kind": "translate", "vector_mm": step.vector_mm}


def test_hold_mode_moves_one_beam_onto_the_other(axes):
    result = plan(axes, mode="hold", hold="K", limits=Limits(max_step_deg=100, max_step_mm=1000))
    assert {s.beam for s in result.steps} == {"L"}
    state = _final(axes, [_exact(s) for s in result.steps])
    assert np.array_equal(state["K"][0], axes["K"].points_mm)  # held beam untouched
    _colinear(state, 1e-9)


def test_a_translation_in_the_cameras_words():
    """The camera frame: x to the image's right, y down, z along the view. Each part of at
    least a tenth of the whole, the largest first; the rest left out."""
    assert in_camera_words([-12.0, 3.0, -45.0]) == "45.0 mm toward the camera, 12.0 mm left"  # 3 < 4.7
    assert in_camera_words([0.0, -10.0, 0.0]) == "10.0 mm up"
    assert in_camera_words([5.0, 5.0, 5.0]) == "5.0 mm right, 5.0 mm down, 5.0 mm away from the camera"
    assert in_camera_words([0.0, 0.0, 0.0]) == "none"
    # A plan's whole translation per beam, its split steps summed: the words of the sum.
    axes = {"L": _axis("L", [-250.0, 10.0, 560.0], [1.0, 0.0, 0.0]), "K": _axis("K", [250.0, 0.0, 520.0], [1.0, 0.0, 0.0])}
    result = plan(axes, mode="hold", hold="K", limits=Limits(max_step_deg=10, max_step_mm=10))
    total = sum(np.asarray(s.vector_mm) for s in result.steps if s.kind == "translate")
    assert sum(s.kind == "translate" for s in result.steps) > 1  # split
    words = result.to_json()["translation_words"]["L"]
    assert words == in_camera_words(total) == "40.0 mm toward the camera, 10.0 mm up"


def test_thesis_rotation_axis_for_reference_y():
    d = unit(np.array([0.1, 1.0, -0.2]))
    a = _axis("L", [0, 568, 780], d)
    b = _axis("K", [0, -568, 780], [0, 1, 0])
    result = plan({"L": a, "K": b}, mode="reference", reference=np.array([0, 1.0, 0]),
                  limits=Limits(max_step_deg=100, max_step_mm=1e4, workspace_min_mm=(-1e4,) * 3, workspace_max_mm=(1e4,) * 3))
    g = result.steps[0].axis_direction
    assert np.allclose(g, unit(np.array([-d[2], 0, d[0]])))  # the thesis' G = (-d_z, 0, d_x)
    x_b, y_b, z_b = a.points_mm[-1]
    x_m, y_m, z_m = a.midpoint_mm
    phi = math.degrees(math.atan(math.hypot(x_b - x_m, z_b - z_m) / (y_b - y_m)))
    assert result.steps[0].angle_deg == pytest.approx(phi, abs=1e-9)


def test_large_steps_are_split(axes):
    tilted = {"L": _axis("L", [-235, 0, 530], [1, math.tan(math.radians(12)), 0]),
              "K": _axis("K", [235, 0, 530], [1, 0, 0])}
    result = plan(tilted, mode="hold", hold="K", limits=Limits(max_step_deg=5, max_step_mm=20))
    rot = [s for s in result.steps if s.kind == "rotate"]
    assert len(rot) == 3 and all(abs(s.angle_deg - 4.0) < 1e-9 for s in rot)
    trans = [s for s in result.steps if s.kind == "translate"]
    assert all(np.linalg.norm(s.vector_mm) <= 20 + 1e-9 for s in trans)
    _colinear(_final(tilted, [_exact(s) for s in result.steps]), 1e-9)


def test_a_move_out_of_the_workspace_is_refused(axes):
    with pytest.raises(PlanError, match="leave the workspace"):
        plan(axes, mode="reference", reference=np.array([1.0, 0, 0]), target_mm=np.array([0, 900.0, 500]))


def test_base_frame_delta_is_the_same_move(axes):
    R_cb, _ = cv2.Rodrigues(np.array([0.3, -1.1, 0.4]))
    t_cb = np.array([-500.0, 300.0, 450.0])
    step = plan(axes, mode="hold", hold="K").steps[0]
    rotvec, trans = step.in_base(Transform(R_cb, t_cb))
    R_b, _ = cv2.Rodrigues(np.radians(rotvec))
    p_cam = axes["L"].points_mm
    p_base = (p_cam - t_cb) @ R_cb  # R_cb^T (p - t)
    moved_base = p_base @ R_b.T + trans
    R, t = step.matrix()
    assert np.allclose(moved_base @ R_cb.T + t_cb, p_cam @ R.T + t, atol=1e-9)


def test_misalignment_definition():
    a = _axis("L", [0, 0, 500], [1, 0, 0])
    b = _axis("K", [300, 2.0, 500], [1, 0, 0])
    assert misalignment(a, b) == {"angle_deg": 0.0, "offset_mm": pytest.approx(2.0)}


def test_measurements_with_a_missing_beam_are_refused():
    with pytest.raises(PlanError, match="beam K not found: stripe of plane K2 not found"):
        axes_from_measurement({"cylinders": [
            {"label": "L", "found": True, "direction": [1, 0, 0], "axis_points": [[0, 0, 1], [1, 0, 1]]},
            {"label": "K", "found": False, "reason": "stripe of plane K2 not found"}]})
    with pytest.raises(PlanError, match="malformed"):
        axes_from_measurement({"cylinders": [{"label": "L", "found": True}]})


@pytest.mark.parametrize("mode", ["hold", "reference"])
def test_a_smaller_step_goes_that_fraction_of_the_way(axes, mode):
    """Half the way, by independent kinematics: each beam's direction turned half the angle
    and its middle moved half the distance of the whole plan; what is left is predicted."""
    kw = dict(mode=mode, reference=np.array([1.0, 0.0, 0.0]))
    whole, half = plan(axes, **kw), plan(axes, fraction=0.5, **kw)
    assert half.fraction == 0.5 and half.to_json()["fraction"] == 0.5
    full_state, half_state = _final(axes, whole.to_json()["steps"]), _final(axes, half.to_json()["steps"])
    for label, a in axes.items():
        (p_full, d_full), (p_half, d_half) = full_state[label], half_state[label]
        assert math.isclose(angle_between_deg(a.direction, d_half), angle_between_deg(a.direction, d_full) / 2,
                            abs_tol=1e-5)  # the JSON's rounding
        mid, mid_full, mid_half = a.points_mm.mean(axis=0), p_full.mean(axis=0), p_half.mean(axis=0)
        assert np.allclose(mid_half, (mid + mid_full) / 2, atol=1e-3)
    left = misalignment(*(Axis(k, p, d) for k, (p, d) in half_state.items()))
    assert math.isclose(half.predicted["angle_deg"], left["angle_deg"], abs_tol=1e-5)
    assert half.predicted["offset_mm"] > 0.1 * misalignment(*axes.values())["offset_mm"]
    for bad in (0.0, 1.5, float("nan"), -0.5):
        with pytest.raises(PlanError, match="fraction"):
            plan(axes, fraction=bad, **kw)
