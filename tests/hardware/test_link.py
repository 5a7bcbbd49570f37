"""Host link against the simulated controller over a real pseudo-terminal (and TCP).

Every fault ends in the right host state, and the arms make each motion exactly once:
the controller's record of executed motions is the count.
"""

import threading
import time

import numpy as np
import pytest

from hardware.link import ControllerLink
from hardware.motion import MoveState
from hardware.protocol import (ERR_ALARM, ERR_ARGS, ERR_STEP, ERR_WORKSPACE, FrameError, checksum, crc16, frame,
                               unframe)
from hardware.sim.arms import SimArms
from hardware.sim.controller import SimController
from vision.geometry import Transform


def _arms():
    home = {"L": Transform.identity(), "K": Transform.from_rotvec_deg([0, 0, 0], [400.0, 0, 0])}
    return SimArms({"L": Transform.identity(), "K": Transform.identity()}, home, radius_mm=25, length_mm=380)


@pytest.fixture
def station():
    arms = _arms()
    ctl = SimController(arms, speed_mm_s=200.0, speed_deg_s=50.0, seed=1)
    path = ctl.start_pty()
    link = ControllerLink(path, reply_timeout_s=0.3)
    link.connect()
    yield ctl, link, arms
    link.close()
    ctl.close()


def _completed(ctl):
    return [m.seq for m in ctl.executed if m.completed]


def test_framing():
    assert checksum(b"N1 STATUS") == (ord("N") ^ ord("1") ^ ord(" ") ^ ord("S") ^ ord("T") ^ ord("A")
                                      ^ ord("T") ^ ord("U") ^ ord("S"))
    assert unframe(frame("N7 MOVE L 1 2 3 4 5 6")) == "N7 MOVE L 1 2 3 4 5 6"
    bad = bytearray(frame("N7 STOP"))
    bad[1] ^= 0x01
    with pytest.raises(FrameError):
        unframe(bytes(bad))


def test_crc_catches_the_two_bit_error_the_xor_passes():
    line = frame("N7 MOVE L 0.000000 0.000000 0.000000 1.000000 0.000000 0.000000")
    # Bit 1 flipped in two bytes: "1.0" -> "3.2"; the XOR of the body is unchanged.
    i = line.index(b"1.000000")
    bad = bytearray(line)
    bad[i] ^= 0x02
    bad[i + 2] ^= 0x02
    assert unframe(bytes(bad)).endswith("3.200000 0.000000 0.000000")  # version 1 takes a 3.2 mm move
    good2 = frame("N7 MOVE L 0.000000 0.000000 0.000000 1.000000 0.000000 0.000000", 2)
    bad2 = bytearray(good2)
    j = good2.index(b"1.000000")
    bad2[j] ^= 0x02
    bad2[j + 2] ^= 0x02
    with pytest.raises(FrameError):
        unframe(bytes(bad2), 2)
    assert crc16(b"123456789") == 0x29B1  # the CRC-16/CCITT-FALSE check value
    with pytest.raises(FrameError):
        unframe(line, 2)  # each version takes only its own framing
    with pytest.raises(FrameError):
        unframe(good2, 1)


def test_an_old_controller_is_spoken_to_in_version_1():
    arms = _arms()
    ctl = SimController(arms, speed_mm_s=200.0, speed_deg_s=50.0, seed=1, max_protocol=1)
    link = ControllerLink(ctl.start_pty(), reply_timeout_s=0.3)
    try:
        link.connect()
        assert link.protocol == 1 and ctl.protocol == 1
        move = link.move("L", [0, 0, 0], [5.0, 0, 0])
        assert link.wait(move) == MoveState.DONE and _completed(ctl) == [move.seq]
    finally:
        link.close()
        ctl.close()


def test_handshake_and_move(station):
    ctl, link, arms = station
    assert link.info["protocol"] == "3" and link.protocol == 3 and link.info["arms"] == "L,K"
    assert len(link.boot) == 8 and link.info["heartbeat_ms"] == "250"
    move = link.move("L", [0, 0, 2.0], [10.0, -5.0, 0])
    assert move.state == MoveState.ACCEPTED
    assert link.wait(move) == MoveState.DONE
    assert _completed(ctl) == [move.seq]
    pose = arms.pose("L")
    # The actuation error is a few per cent of the move.
    assert np.allclose(pose.t, [10, -5, 0], atol=1.0)
    assert abs(np.linalg.norm(pose.rotvec_deg) - 2.0) < 0.2
    status = link.read_status()
    assert status["state"] == "idle" and status["done"] == move.seq
    assert np.allclose(status["poses"]["L"][1], pose.t, atol=1e-5)


def test_duplicate_sequence_number_is_acknowledged_not_executed(station):
    ctl, link, _ = station
    line = frame("N40 MOVE L 0 0 0 5 0 0", link.protocol)
    for _ in range(3):
        ctl.feed(line)
    time.sleep(0.5)
    assert _completed(ctl) == [40]


@pytest.mark.slow
def test_corrupted_and_dropped_lines_both_ways(station):
    ctl, link, _ = station
    ctl.faults.corrupt_rx = 0.3
    ctl.faults.drop_rx = 0.2
    ctl.faults.corrupt_tx = 0.2
    ctl.faults.drop_tx = 0.1
    link.retries = 6
    moves = [link.move("K", [0, 0, 0], [1.0, 0, 0]) for _ in range(10)]
    for m in moves:
        link.wait(m)
    done = [m.seq for m in moves if m.state == MoveState.DONE]
    # Every move the host believes done was executed once; none executed twice;
    # nothing executed that the host does not account for.
    assert sorted(_completed(ctl)) == sorted(done)
    assert len(set(_completed(ctl))) == len(_completed(ctl))
    assert all(m.state in (MoveState.DONE, MoveState.UNKNOWN) for m in moves)
    assert len(done) >= 7


def test_delayed_replies_are_not_resent_blindly(station):
    ctl, link, _ = station
    ctl.faults.delay_s = 0.5  # longer than the host's reply timeout
    move = link.move("L", [0, 0, 0], [3.0, 0, 0])
    assert move.state in (MoveState.ACCEPTED, MoveState.DONE)  # learned by QUERY
    assert link.wait(move) == MoveState.DONE
    ctl.faults.delay_s = 0.0
    assert _completed(ctl) == [move.seq]


def test_lost_done_is_recovered_by_query(station):
    ctl, link, _ = station
    ctl.faults.lose_next_done = True
    move = link.move("L", [0, 0, 0], [4.0, 0, 0])
    assert link.wait(move) == MoveState.DONE
    assert _completed(ctl) == [move.seq]


def test_stuck_motion_becomes_unknown_with_reason(station):
    ctl, link, _ = station
    ctl.faults.stick_next_move = True
    move = link.move("L", [0, 0, 0], [4.0, 0, 0])
    assert link.wait(move, timeout_s=1.0) == MoveState.UNKNOWN
    assert "not finished" in move.reason and "moving" in move.reason
    link.stop()
    assert _completed(ctl) == []


def test_a_slow_motion_still_getting_somewhere_is_waited_for(station):
    # The arm moves ten times slower than the link assumes (a loaded simulator, a slower
    # acceleration): past its budget, its position still changes at each look: done, not unknown.
    ctl, link, _ = station
    ctl.speed_mm_s = 2.0
    move = link.move("L", [0, 0, 0], [3.0, 0, 0])
    assert link.wait(move, timeout_s=0.5) == MoveState.DONE, move.reason
    assert _completed(ctl) == [move.seq]


def test_estop_halts_at_once_and_alarm_needs_reset(station):
    ctl, link, arms = station
    ctl.speed_mm_s = 10.0
    move = link.move("L", [0, 0, 0], [20.0, 0, 0])
    time.sleep(0.3)
    link.estop()
    assert link.wait(move) == MoveState.CANCELLED
    halted_at = arms.pose("L").t.copy()
    assert 0 < halted_at[0] < 15
    time.sleep(0.3)
    assert np.allclose(arms.pose("L").t, halted_at)  # nothing moves after the stop
    assert link.alarm == "estop"
    refused = link.move("L", [0, 0, 0], [1.0, 0, 0])
    assert refused.state == MoveState.REFUSED and refused.reason.startswith(ERR_ALARM)
    link.reset()
    again = link.move("L", [0, 0, 0], [1.0, 0, 0])
    assert link.wait(again) == MoveState.DONE
    assert _completed(ctl) == [again.seq]


def test_a_lost_estop_byte_is_sent_again_until_confirmed(station):
    ctl, link, arms = station
    ctl.speed_mm_s = 10.0
    ctl.faults.ignore_estop_bytes = 2  # the first two "!" never reach the controller
    move = link.move("L", [0, 0, 0], [20.0, 0, 0])
    time.sleep(0.2)
    assert move.state == MoveState.ACCEPTED and ctl.state == "moving"
    link.estop()
    assert link.estop_confirmed is False
    assert link.wait(move, timeout_s=3.0) == MoveState.CANCELLED  # halted by a resent byte or the STOP line
    deadline = time.monotonic() + 3.0
    while not link.estop_confirmed and time.monotonic() < deadline:
        time.sleep(0.02)
    assert link.estop_confirmed and ctl.state == "alarm" and ctl.faults.ignore_estop_bytes == 0
    assert _completed(ctl) == []  # the motion never finished


def test_estop_while_a_command_is_in_flight(station):
    ctl, link, _ = station
    ctl.faults.delay_s = 0.4
    ctl.speed_mm_s = 10.0
    t = threading.Thread(target=lambda: link.move("K", [0, 0, 0], [10.0, 0, 0]))
    t.start()
    time.sleep(0.05)
    link.estop()  # does not wait for the command lock
    t.join()
    time.sleep(0.6)
    assert ctl.state == "alarm"
    assert _completed(ctl) == []


def test_firmware_limits_refuse_whatever_the_host_sent(station):
    ctl, link, _ = station
    big = link.move("L", [0, 0, 30.0], [0, 0, 0])
    assert big.state == MoveState.REFUSED and big.reason.startswith(ERR_STEP)
    far = [link.move("L", [0, 0, 0], [45.0, 0, 0]) for _ in range(4)]
    for m in far:
        link.wait(m)
    assert far[-1].state == MoveState.REFUSED and far[-1].reason.startswith(ERR_WORKSPACE)
    assert [m.state for m in far[:3]] == [MoveState.DONE] * 3
    assert link.move("Z", [0, 0, 0], [1, 0, 0]).reason.startswith(ERR_ARGS)


def test_injected_alarm(station):
    ctl, link, _ = station
    ctl.raise_alarm("limit")
    time.sleep(0.1)
    assert link.alarm == "limit"
    assert link.move("K", [0, 0, 0], [1, 0, 0]).reason.startswith(ERR_ALARM)


@pytest.mark.slow
@pytest.mark.parametrize("version", [2, 3])
def test_disconnect_mid_move_over_tcp(version):
    # A cut cable: a version 2 controller moves on (the host learns the outcome after
    # reconnecting); a version 3 one halts as soon as the heartbeat stops (the dead-man),
    # and the host learns that instead.
    arms = _arms()
    ctl = SimController(arms, speed_mm_s=20.0, seed=2, max_protocol=version)
    port = ctl.start_tcp()
    link = ControllerLink(f"socket://127.0.0.1:{port}", reply_timeout_s=0.3, heartbeat_ms=100)
    try:
        link.connect()
        ctl.faults.disconnect_mid_move = True
        move = link.move("L", [0, 0, 0], [10.0, 0, 0])
        assert move.state == MoveState.ACCEPTED
        if version == 2:
            assert link.wait(move) == MoveState.DONE
            assert _completed(ctl) == [move.seq]
        else:
            assert link.wait(move) == MoveState.CANCELLED
            assert ctl.executed[0].seq == move.seq and not ctl.executed[0].completed and ctl.alarm == "heartbeat"
            link.reset()
        assert link.reconnects >= 1
        nxt = link.move("L", [0, 0, 0], [-10.0, 0, 0])
        assert link.wait(nxt) == MoveState.DONE
        assert _completed(ctl)[-1] == nxt.seq
    finally:
        link.close()
        ctl.close()


def test_restarted_host_continues_after_the_last_sequence_number(station):
    ctl, link, _ = station
    first = link.move("L", [0, 0, 0], [2.0, 0, 0])
    link.wait(first)
    link.close()
    fresh = ControllerLink(link.url, reply_timeout_s=0.3)
    fresh.connect()
    try:
        move = fresh.move("L", [0, 0, 0], [2.0, 0, 0])
        assert move.seq > first.seq
        assert fresh.wait(move) == MoveState.DONE
        assert _completed(ctl) == [first.seq, move.seq]
    finally:
        fresh.close()


def test_a_port_that_fails_under_the_heartbeat_does_not_end_it(station):
    """A tty closed under a write fails in its drain with termios' error, which is not an
    OSError: the heartbeat (and the e-stop byte, the same write) takes it as the port's
    failure, and beats on."""
    termios = pytest.importorskip("termios")
    ctl, link, _ = station
    port = link._line._port
    failed = threading.Event()

    def flush():
        failed.set()
        raise termios.error(9, "Bad file descriptor")

    port.flush = flush
    assert failed.wait(5.0), "no heartbeat reached the port"
    del port.flush  # the port's own again
    assert "heartbeat" in link.last_error and "Bad file descriptor" in link.last_error
    assert link._heartbeat.is_alive()
