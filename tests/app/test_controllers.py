"""A controller per arm, a joint positioner, homing and soft limits on the running
simulated station (real ptys, real frames, real SQLite)."""

import time

import pytest

from app.config import StationConfig
from app.homing import home_arm
from app.loop import RELEASE_HOLDOFF_S, State
from app.refusals import Conflict
from app.station import Station


def _until(predicate, timeout_s: float) -> bool:
    """Whether ``predicate()`` came true within the timeout (a state of the link, not the loop's)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _config(**extra):
    base = {"sim": {"seed": 5, "speed_mm_s": 100.0, "speed_deg_s": 25.0}, "loop": {"stable_frames": 4}}
    for key, value in extra.items():
        base[key] = {**base.get(key, {}), **value}
    return StationConfig.model_validate(base)


def test_a_controller_per_arm_each_e_stopped_and_confirmed(tmp_path):
    cfg = _config(arms={"L": {"controller": "sim://per-arm-L"}, "K": {"controller": "sim://per-arm-K"}},
                  alignment={"mode": "reference"})
    st = Station(cfg, tmp_path).start()
    try:
        assert [c.labels for c in st.sim.controllers.values()] == [["L"], ["K"]]
        assert sorted(st.controllers.arms) == ["K", "L"]
        assert [c["url"] for c in st.controllers.status()["controllers"]] == ["sim://per-arm-L", "sim://per-arm-K"]
        assert st.loop.wait_for(lambda l: l.current_proposal() is not None, 30), (st.loop.state, st.loop.reason)
        p = st.loop.current_proposal()
        assert {m.arm for m in p.moves} == {"L", "K"}  # both arms move, each through its own controller
        st.loop.approve(p.id, "op")
        st.loop.estop("op")
        assert _until(lambda: all(c.state == "alarm" and c.alarm == "estop" for c in st.sim.controllers.values()), 5)
        assert _until(lambda: st.controllers.estop_confirmed is True, 5)  # each controller answered
        assert st.controllers.unconfirmed() == []
        assert st.loop.wait_for(lambda l: l._worker is None or not l._worker.is_alive(), 10)
        time.sleep(RELEASE_HOLDOFF_S)  # the loop's own hold-off after an e-stop
        st.loop.release("op")
        assert st.loop.state == State.MEASURING
        assert all(c.state == "idle" for c in st.sim.controllers.values())
    finally:
        st.stop()


@pytest.mark.slow  # the station's whole way to coaxial, real-time motions and homing
def test_a_joint_positioner_is_homed_then_reaches_coaxial(tmp_path):
    st = Station(_config(sim={"arm_kind": "joint"}), tmp_path).start()
    try:
        assert st.loop.wait_for(lambda l: l.current_proposal() is not None, 30), (st.loop.state, st.loop.reason)
        p = st.loop.current_proposal()
        assert "not homed" in st.loop.reason
        with pytest.raises(Conflict, match="not homed"):
            st.loop.approve(p.id, "op")
        for arm in ("L", "K"):
            assert home_arm(arm, loop=st.loop, controllers=st.controllers, audit=st.audit, who="op") == "done"
        st.loop.set_auto(True, "op")
        assert st.loop.wait_for(lambda l: l.state == State.ALIGNED, 60), (st.loop.state, st.loop.reason)
        last = st.loop.history[-1]["measured"]
        assert last["angle_deg"] < 0.05 and last["offset_mm"] < 0.1
        # Every move went to the positioner as axis values within its soft limits.
        model = st.controllers.models["K"]
        for arm in ("L", "K"):
            q = st.controllers.position(arm)
            assert len(q) == 4 and not model.outside(q)
    finally:
        st.stop()


def test_a_move_beyond_the_soft_limits_is_never_offered(tmp_path):
    # The positioner tilts 10 deg at most; beams that start more than that out of line
    # have no proposal, and the reason names the arm and the limit.
    st = Station(_config(sim={"arm_kind": "joint", "start_tilt_deg": 20.0, "seed": 8}), tmp_path).start()
    try:
        assert st.loop.wait_for(lambda l: "soft limits" in l.reason, 30), (st.loop.state, st.loop.reason)
        assert st.loop.current_proposal() is None and st.loop.state == State.MEASURING
        assert "arm" in st.loop.reason and "beyond its soft limits" in st.loop.reason
    finally:
        st.stop()


def test_every_named_arm_on_its_own_controller_needs_no_serial_url():
    cfg = StationConfig.model_validate({"arms": {"L": {"controller": "/dev/ttyACM0"}, "K": {"controller": "ur://127.0.0.1"}}})
    assert cfg.controller_urls() == {"L": "/dev/ttyACM0", "K": "ur://127.0.0.1"} and not cfg.simulated
