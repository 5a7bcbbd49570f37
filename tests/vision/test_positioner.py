"""Arm models and the planner's moves made with them, against geometry computed here."""

import math

import numpy as np
import pytest

from vision.geometry import Axis, Transform, rotation_about, unit
from vision.planner import misalignment, plan
from vision.positioner import ArmModel, CapsError, LimitsError, free_model, realise


def _gonio(limit_deg=10.0, limit_mm=50.0, centre=(0.0, 0.0, 0.0)):
    return ArmModel("L", "joint", "gonio4", ("a", "b", "y", "z"), ("deg", "deg", "mm", "mm"),
                    frozenset({"ry", "rz", "ty", "tz"}), (0.001,) * 4, (-limit_deg, -limit_deg, -limit_mm, -limit_mm),
                    (limit_deg, limit_deg, limit_mm, limit_mm), (5.0, 5.0, 20.0, 20.0), (20.0, 20.0, 100.0, 100.0),
                    16, True, centre)


def test_gonio4_kinematics_as_the_protocol_writes_them():
    c = np.array([10.0, 20.0, 30.0])
    m = _gonio(centre=tuple(c))
    T = m.hand([30.0, 0, 5.0, -2.0])  # a: 30 deg about base z through c, then the stage
    assert np.allclose(T.apply(c), c + [0, 5.0, -2.0])  # the centre only shifts
    assert np.allclose(T.R @ [1.0, 0, 0], [math.cos(math.radians(30)), math.sin(math.radians(30)), 0])
    T = m.hand([0, 20.0, 0, 0])  # b: about base y, carried by a
    assert np.allclose(T.R @ [1.0, 0, 0], [math.cos(math.radians(20)), 0, -math.sin(math.radians(20))])
    # Both: b's axis turned by a.
    expected = rotation_about(np.array([0, 0, 1.0]), math.radians(10)) @ rotation_about(np.array([0, 1.0, 0]),
                                                                                       math.radians(-5))
    assert np.allclose(m.hand([10.0, -5.0, 0, 0]).R, expected)


@pytest.mark.parametrize("seed", range(5))
def test_a_four_axis_arm_reaches_any_line_within_its_limits(seed):
    rng = np.random.default_rng(seed)
    m = _gonio(centre=(0.0, 3.0, -4.0))
    q_true = rng.uniform([-8, -8, -40, -40], [8, 8, 40, 40])
    line_now = (np.array([0.0, 3.0, -4.0]), np.array([1.0, 0.0, 0.0]))
    T = m.hand(q_true)
    wanted = (T.apply(line_now[0]) + 37.0 * (T.R @ line_now[1]), T.R @ line_now[1])  # any point of the line
    q, angle, offset = m.solve(np.zeros(4), line_now, wanted)
    assert angle < 1e-6 and offset < 1e-6
    # The line reached is the wanted one, computed independently from q.
    got = m.hand(q)
    d = got.R @ line_now[1]
    assert math.degrees(math.acos(min(1.0, abs(d @ unit(wanted[1]))))) < 1e-6


def test_a_masked_cartesian_arm_keeps_its_missing_axes_and_says_what_is_left():
    m = ArmModel("L", dof=frozenset({"ry", "rz", "ty", "tz"}))
    q_now = np.array([1.0, 2.0, 3.0, 100.0, 5.0, 6.0])
    T0 = m.hand(q_now)
    line_now = (T0.t, T0.R @ [1.0, 0, 0])
    D = Transform.from_rotvec_deg([0, 0.5, -0.7], [0, 2.0, -3.0])
    wanted = (D.apply(line_now[0]), D.R @ line_now[1])
    q, angle, offset = m.solve(q_now, line_now, wanted)
    assert q[0] == q_now[0] and q[3] == q_now[3]  # rx and tx never change
    assert angle < 1e-4 and offset < 1e-3  # two tilts and two shifts suffice for a line


def _axes(tilt_deg=3.0):
    d = np.array([math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg)), 0.0])
    L = Axis("L", np.array([[-400.0, 5, 500], [-400.0, 5, 500] + 300 * d]), d, 0.01, 0.01)
    K = Axis("K", np.array([[100.0, 0, 500], [400.0, 0, 500]]), np.array([1.0, 0, 0]), 0.01, 0.01)
    return {"L": L, "K": K}


T_CB = {"L": Transform(rotation_about(np.array([1.0, 0, 0]), math.radians(90)), np.array([-500.0, 300, 500])),
        "K": Transform.identity()}


def test_a_free_arm_makes_the_plan_exactly():
    axes = _axes()
    p = plan(axes, mode="hold", hold="K")
    made = realise(p, T_CB, {"L": free_model("L")}, {"L": np.zeros(6)})
    for step, move in zip(p.steps, made.moves):
        rotvec, trans = step.in_base(T_CB["L"])
        assert np.allclose(move.rotvec_deg, rotvec) and np.allclose(move.translation_mm, trans)
    assert made.exact and made.predicted["angle_deg"] < 1e-9 and made.predicted["offset_mm"] < 1e-6


def test_a_four_axis_arm_makes_the_plan_and_its_prediction_is_its_own():
    axes = _axes()
    p = plan(axes, mode="hold", hold="K")
    T_bc = T_CB["L"].inverse()
    m = _gonio(centre=tuple(T_bc.apply(axes["L"].midpoint_mm)))
    made = realise(p, T_CB, {"L": m}, {"L": np.zeros(4)})
    # Independent truth: the arm's own kinematics from its first to its last position.
    D = T_CB["L"] @ m.motion(np.zeros(4), made.moves[-1].q_to) @ T_bc
    after = Axis("L", D.apply(axes["L"].points_mm), D.R @ axes["L"].direction)
    truth = misalignment(after, axes["K"])
    assert truth["angle_deg"] < 1e-5 and truth["offset_mm"] < 1e-4
    assert made.predicted["angle_deg"] == pytest.approx(truth["angle_deg"], abs=1e-9)


def test_a_plan_beyond_the_soft_limits_is_not_offered():
    axes = _axes(tilt_deg=3.0)
    p = plan(axes, mode="hold", hold="K")
    T_bc = T_CB["L"].inverse()
    m = _gonio(limit_deg=1.0, centre=tuple(T_bc.apply(axes["L"].midpoint_mm)))  # 3 deg needs more than 1
    with pytest.raises(LimitsError, match="arm L beyond its soft limits"):
        realise(p, T_CB, {"L": m}, {"L": np.zeros(4)})


def test_trapezoid_durations():
    m = ArmModel("L", speed=(5.0,) * 6, accel=(20.0,) * 6)
    assert m.duration_s(np.zeros(6), [10.0, 0, 0, 0, 0, 0]) == pytest.approx(10 / 5 + 5 / 20)  # cruises
    assert m.duration_s(np.zeros(6), [0.5, 0, 0, 0, 0, 0]) == pytest.approx(2 * math.sqrt(0.5 / 20))  # never does


def test_caps_round_trip_and_refusals_name_the_field():
    m = _gonio(centre=(1.25, -3.5, 100.125))
    fields = dict(w.split("=", 1) for w in m.to_caps(homed=False).split())
    assert ArmModel.from_caps(fields) == m and fields["homed"] == "0"
    for key, bad, says in (("kind", "scara", "kind"), ("min", "1,2,3", "min"), ("max", "-20,-20,-60,-60", "min, max"),
                           ("axes", "a,b,c,d", "axes"), ("speed", "5,5,nan,20", "speed"), ("dof", "rq", "dof")):
        with pytest.raises(CapsError, match=says):
            ArmModel.from_caps({**fields, key: bad})
    with pytest.raises(CapsError, match="no field 'queue'"):
        ArmModel.from_caps({k: v for k, v in fields.items() if k != "queue"})
