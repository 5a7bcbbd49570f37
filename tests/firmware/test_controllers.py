"""The link and its faults against three controllers (the simulator, the firmware's host
build, its AVR build under simavr), and the truth at the firmware's step pins: every
commanded step made once, none lost or added, over moves, e-stops, stops and restarts."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hardware.link import ControllerLink
from hardware.motion import MoveState
from hardware.protocol import ERR_ALARM, ERR_NOT_AT, ERR_NOT_HOMED, ERR_WORKSPACE, frame, sign

from tests.firmware.conftest import KINDS, Rig


def _steps(link, q):
    return tuple(int(round(v / r)) for v, r in zip(q, link.models["L"].resolution))


def _home(link):
    home = link.home("L")
    assert link.wait(home) == MoveState.DONE, home.reason
    assert link.read_status()["homed"]["L"]


def _moveto(link, target):
    start = link.read_status()["positions"]["L"]
    move = link.move("L", [0] * 3, [0] * 3, target=target, start=start)
    if move.state == MoveState.ACCEPTED:
        link.wait(move)
    return move


def test_handshake_and_capabilities(rig):
    r, link = rig
    assert link.protocol == 3 and len(link.boot) == 8 and set(link.boot) <= set("0123456789abcdef")
    m = link.models["L"]
    assert (m.kind, m.mechanism, m.axes, m.homing) == ("joint", "gonio4", ("a", "b", "y", "z"), True)
    assert link.read_status()["homed"]["L"] is False


def test_hello_and_its_answer_are_signed(rig):
    """Version 3 signs HELLO and its answer inside their version 1 framing: a HELLO whose
    signature does not match is not acted on (rs); the controller signs its answer (the link
    takes no unsigned version 3 answer: the handshake above is the proof)."""
    r, link = rig
    good = sign(f"N0 HELLO 3 heartbeat_ms={link.heartbeat_ms}")
    bad = good[:-4] + ("0000" if not good.endswith("0000") else "FFFF")
    with link._cmd_lock:
        refused = link._exchange(0, frame(bad, 1))
        answer = link._exchange(0, frame(good, 1))
    assert refused is not None and refused.kind == "rs"
    assert answer.kind == "ok" and answer.fields["protocol"] == "3" and answer.fields["boot"] == link.boot
    assert "crc" not in answer.fields  # checked, and taken off, by the link's reader


def test_homing_then_moves_land_exactly_at_the_pins(rig):
    r, link = rig
    refused = _moveto(link, [1.0, 0, 0, 0])
    assert refused.state == MoveState.REFUSED and refused.reason.startswith(ERR_NOT_HOMED)
    _home(link)
    if r.pins():
        assert r.pins()["mechanism"] == (0, 0, 0, 0)  # at each reference switch, to the step
    target = [1.5, -0.75, 3.0, -2.0]
    assert _moveto(link, target).state == MoveState.DONE
    assert np.allclose(link.read_status()["positions"]["L"], target, atol=max(link.models["L"].resolution))
    if r.pins():
        assert r.pins()["mechanism"] == _steps(link, target)


def test_a_repeat_does_nothing_and_a_stale_from_is_refused(rig):
    r, link = rig
    _home(link)
    target = [0.5, 0.5, 1.0, 1.0]
    assert _moveto(link, target).state == MoveState.DONE
    before = r.pins()
    again = link.move("L", [0] * 3, [0] * 3, target=target, start=np.zeros(4))  # its FROM is stale, its target made
    assert link.wait(again) == MoveState.DONE
    stale = link.move("L", [0] * 3, [0] * 3, target=[1.0, 1.0, 2.0, 2.0], start=np.zeros(4))
    assert stale.state == MoveState.REFUSED and stale.reason.startswith(ERR_NOT_AT)
    assert r.pins() == before  # not one step


def test_the_camera_trigger_counts_its_exposures(rig):
    r, link = rig
    link.trigger(5)
    deadline = time.monotonic() + 5
    while (link.read_status()["exposures"] or 0) < 3 and time.monotonic() < deadline:
        pass
    link.trigger(0)
    counted = link.read_status()["exposures"]
    assert counted >= 3 and link.set_projector("L1", True)["exposures"] == counted == link.read_status()["exposures"]
    if r.pins():
        assert r.pins()["triggers"] == counted and r.pins()["projectors"] & 1  # L1 is the first output


def test_soft_limits_refuse_whatever_the_host_sent(rig):
    r, link = rig
    _home(link)
    beyond = _moveto(link, [0, 0, 0, 80.0])
    assert beyond.state == MoveState.REFUSED and beyond.reason.startswith(ERR_WORKSPACE)


@pytest.mark.parametrize("kind", KINDS)
def test_exactly_once_on_a_line_that_loses_bytes(kind, builds, tmp_path):
    # One byte in 30 lost between the port and the controller (for the AVR, between the
    # pty and its USART): every move still made once, to the step.
    r = Rig(kind, builds, tmp_path, drop_rx=0.03)
    link = ControllerLink(r.url, reply_timeout_s=0.3, retries=6)
    try:
        link.connect()
        _home(link)
        rng = np.random.default_rng(3)
        for _ in range(5):
            target = np.round(rng.uniform(-1, 1, 4), 3)
            move = _moveto(link, target)
            assert move.state == MoveState.DONE, move.reason
            if r.pins():
                assert r.pins()["mechanism"] == _steps(link, target)
    finally:
        link.close()
        r.close()


def _long_move(link):
    start = link.read_status()["positions"]["L"]
    move = link.move("L", [0] * 3, [0] * 3, target=[8.0, 0, 0, 0], start=start)  # about 2 s
    assert move.state == MoveState.ACCEPTED
    deadline = time.monotonic() + 5
    while link.read_status()["positions"]["L"][0] < 0.5 and time.monotonic() < deadline:
        pass  # under way: half a degree made of eight
    return move


def test_the_estop_halts_at_once_and_is_confirmed(rig):
    r, link = rig
    _home(link)
    move = _long_move(link)
    link.estop()
    assert link.wait(move) == MoveState.CANCELLED
    st = link.read_status()
    assert st["state"] == "alarm" and st["alarm"] == "estop" and link.estop_confirmed
    assert 0 < st["positions"]["L"][0] < 8.0  # halted part-way
    if r.pins():
        # The counts it reports are the steps it made, to the step.
        assert r.pins()["mechanism"] == _steps(link, st["positions"]["L"])
    if r.kind == "avr":
        p = r.pins()
        # No step edge more than one stepping tick (100 us, 1600 cycles) after the USART has
        # the "!" byte, one byte time (1360 cycles) after the harness put it on the line.
        assert p["last_edge_cycle"] - p["estop_cycle"] < 1360 + 1600 or p["last_edge_cycle"] < p["estop_cycle"]
    refused = _moveto(link, [0, 0, 0, 0])
    assert refused.state == MoveState.REFUSED and refused.reason.startswith(ERR_ALARM)
    link.reset()
    assert _moveto(link, [0, 0, 0, 0]).state == MoveState.DONE


def test_a_restart_mid_move_is_never_a_resend(rig):
    r, link = rig
    _home(link)
    boot = link.boot
    move = _long_move(link)
    r.restart()
    assert link.wait(move) == MoveState.UNKNOWN and "restarted" in move.reason
    assert link.restart and f"N{move.seq} MOVETO of arm L" in link.restart and link.boot != boot
    halted_at = r.pins()
    later = _moveto(link, [0, 0, 0, 0])
    assert later.state == MoveState.REFUSED and "not sent" in later.reason
    link.acknowledge_restart()
    assert _moveto(link, [0, 0, 0, 0]).reason.startswith(ERR_NOT_HOMED)  # its steppers lost their position
    if r.pins():
        assert r.pins() == halted_at  # nothing ran again
    _home(link)
    assert _moveto(link, [0.25, 0, 0, 0]).state == MoveState.DONE


@pytest.mark.parametrize("kind", [k for k in KINDS if k.values[0] != "sim"])
def test_the_hardware_stop_input(kind, builds, tmp_path):
    r = Rig(kind, builds, tmp_path)
    link = ControllerLink(r.url, reply_timeout_s=0.3)
    try:
        link.connect()
        _home(link)
        move = _long_move(link)
        r.set_pin("hardstop", 1)  # the stop loop opens
        assert link.wait(move) == MoveState.CANCELLED
        assert link.read_status()["alarm"] == "hardstop"
        link.reset()
        assert link.read_status()["alarm"] == "hardstop"  # still open: still stopped
        r.set_pin("hardstop", 0)
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline:  # the input is read every tick; the alarm then stays until RESET
            link.reset()
            if link.read_status()["alarm"] is None:
                break
        assert link.read_status()["alarm"] is None
        assert r.pins()["mechanism"] == _steps(link, link.read_status()["positions"]["L"])
    finally:
        link.close()
        r.close()


@pytest.mark.slow
@pytest.mark.parametrize("kind, moves", [("host", 100), ("avr", 15)])
def test_truth_at_the_pins_over_a_mixed_run(kind, moves, builds, tmp_path):
    """Every step commanded made once, none lost or added: after each move, e-stop, stop or
    restart, the mechanism (counted from the step edges) is where the counts say, and the
    edges add up to the motion made."""
    r = Rig(kind, builds, tmp_path)
    link = ControllerLink(r.url, reply_timeout_s=0.3)
    rng = np.random.default_rng(5)
    start = np.array(r.pins()["mechanism"])
    try:
        link.connect()
        _home(link)
        events = {"done": 0, "estop": 0, "restart": 0}
        for k in range(moves):
            target = np.round(rng.uniform(-0.03, 0.03, 4), 3)
            st = link.read_status()
            q0 = st["positions"]["L"]
            move = link.move("L", [0] * 3, [0] * 3, target=target, start=q0)
            # Done at once when the arm is there already (within TOL on every axis): no step.
            assert move.state in (MoveState.ACCEPTED, MoveState.DONE), move.reason
            if k % 10 == 7:
                link.estop()
                link.wait(move)
                link.reset()
                events["estop"] += 1
            elif k % 25 == 13:
                r.restart()
                link.wait(move)
                deadline = time.monotonic() + 5
                while link.restart is None and time.monotonic() < deadline:
                    link.read_status()  # a restart after the move was done is seen at the next command
                assert link.restart
                link.acknowledge_restart()
                _home(link)
                events["restart"] += 1
            else:
                assert link.wait(move) == MoveState.DONE
                events["done"] += 1
            p = r.pins()
            counts = _steps(link, link.read_status()["positions"]["L"])
            if not link.read_status()["homed"]["L"]:
                continue
            assert p["mechanism"] == counts, (k, p, counts)
            net = np.array(p["edges_up"]) - np.array(p["edges_down"])
            assert tuple(start + net) == p["mechanism"]
        assert events["estop"] and events["restart"] and events["done"] > moves // 2
    finally:
        link.close()
        r.close()
