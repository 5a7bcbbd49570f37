"""Protocol 3 on the real link and the simulated controller over a pseudo-terminal:
capabilities, absolute guarded moves, homing, the dead-man heartbeat, a restart; the
controller's record of the motions it made is the truth."""

import binascii
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hardware.link import ControllerLink
from hardware.motion import MoveState
from hardware.protocol import ERR_NOT_AT, ERR_NOT_HOMED, checksum, frame, parse_reply, sign, signed
from hardware.sim.arms import SimArms
from hardware.sim.controller import SimController
from vision.geometry import Transform


def _arms():
    home = {"L": Transform.identity(), "K": Transform.from_rotvec_deg([0, 0, 0], [400.0, 0, 0])}
    return SimArms({"L": Transform.identity(), "K": Transform.identity()}, home, radius_mm=25, length_mm=380)


def _rig(kind):
    ctl = SimController(_arms(), speed_mm_s=200.0, speed_deg_s=50.0, seed=1, arm_kind=kind)
    link = ControllerLink(ctl.start_pty(), reply_timeout_s=0.3)
    link.connect()
    yield ctl, link
    link.close()
    ctl.close()


@pytest.fixture
def joint():
    yield from _rig("joint")


@pytest.fixture
def cartesian():
    yield from _rig("cartesian")


def _moved(ctl):
    return [m for m in ctl.executed if m.completed]


def test_caps_say_what_each_arm_is(joint):
    ctl, link = joint
    m = link.models["L"]
    assert (m.kind, m.mechanism, m.axes, m.homing) == ("joint", "gonio4", ("a", "b", "y", "z"), True)
    assert m == ctl.models["L"]  # the host knows exactly what the controller said
    assert link.homed == {"L": False, "K": False}


def test_a_joint_arm_refuses_to_move_until_homed_and_lands_on_its_counts(joint):
    ctl, link = joint
    target = np.array([2.0, -1.5, 10.0, -5.0])
    refused = link.move("L", [0] * 3, [0] * 3, target=target, start=np.zeros(4))
    assert refused.state == MoveState.REFUSED and refused.reason.startswith(ERR_NOT_HOMED)
    home = link.home("L")
    assert link.wait(home) == MoveState.DONE and link.read_status()["homed"]["L"]
    move = link.move("L", [0] * 3, [0] * 3, target=target, start=np.zeros(4))
    assert link.wait(move) == MoveState.DONE
    assert np.allclose(link.read_status()["positions"]["L"], target, atol=1e-3)
    # The beam is where the mechanism put it (the 2 % actuation error is the mechanism's).
    pose = ctl.arms.pose("L")
    expected = ctl.models["L"].hand(target) @ Transform.identity()
    assert np.allclose(pose.t, expected.t, atol=0.05 * 10 + 0.05)


def test_moveto_refuses_a_stale_from_and_a_repeat_does_nothing(joint):
    ctl, link = joint
    link.wait(link.home("L"))
    target = np.array([1.0, 1.0, 5.0, 5.0])
    first = link.move("L", [0] * 3, [0] * 3, target=target, start=np.zeros(4))
    assert link.wait(first) == MoveState.DONE
    n = len(_moved(ctl))
    # The same MOVETO again, under a new number (as after a host restart): nothing moves.
    again = link.move("L", [0] * 3, [0] * 3, target=target, start=np.zeros(4))
    assert link.wait(again) == MoveState.DONE and len(_moved(ctl)) == n
    # One planned from where the arm no longer is: refused, nothing moves.
    stale = link.move("L", [0] * 3, [0] * 3, target=target + 2.0, start=np.zeros(4))
    assert stale.state == MoveState.REFUSED and stale.reason.startswith(ERR_NOT_AT)
    assert len(_moved(ctl)) == n and np.allclose(link.read_status()["positions"]["L"], target, atol=1e-3)


def test_moveto_beyond_the_soft_limits_is_refused(joint):
    ctl, link = joint
    link.wait(link.home("L"))
    beyond = link.move("L", [0] * 3, [0] * 3, target=[0, 0, 0, 80.0], start=np.zeros(4))
    assert beyond.state == MoveState.REFUSED and "soft limits" in beyond.reason and _moved(ctl)[-1].seq != beyond.seq


def test_a_cartesian_moveto_starts_from_its_readback(cartesian):
    ctl, link = cartesian
    q0 = link.position("L")
    T = Transform.from_rotvec_deg([0, 0, 1.0], [5.0, 0, 0]) @ link.models["L"].hand(q0)
    move = link.move("L", [0, 0, 1.0], [5.0, 0, 0], target=np.concatenate([T.rotvec_deg, T.t]), start=q0)
    assert move.kind == "MOVETO" and link.wait(move) == MoveState.DONE
    assert np.allclose(ctl.arms.pose("L").t, T.t, atol=0.05 * 5 + 0.05)


def test_a_restart_makes_the_joint_arm_lose_its_position(joint, tmp_path):
    ctl, link = joint
    link.wait(link.home("L"))
    # The port stays (a board behind a USB-serial chip): the boot line and E10 tell.
    ctl.faults.restart_mid_move = ctl.faults.restart_keeps_port = True
    move = link.move("L", [0] * 3, [0] * 3, target=[5.0, 0, 0, 0], start=np.zeros(4))
    assert link.wait(move) == MoveState.UNKNOWN and "restarted" in move.reason
    assert link.restart and f"N{move.seq} MOVETO of arm L" in link.restart
    assert link.read_status()["homed"]["L"] is False  # open-loop steppers: home again
    # Nothing is ever sent again under the restart until it is acknowledged (a release).
    later = link.move("L", [0] * 3, [0] * 3, target=[1.0, 0, 0, 0], start=np.zeros(4))
    assert later.state == MoveState.REFUSED and "not sent" in later.reason
    link.acknowledge_restart()
    assert link.move("L", [0] * 3, [0] * 3, target=[1.0, 0, 0, 0], start=np.zeros(4)).reason.startswith(ERR_NOT_HOMED)


HOST = """
import sys, time
from hardware.link import ControllerLink
link = ControllerLink(sys.argv[1], reply_timeout_s=0.3, heartbeat_ms=150)
link.connect()
m = link.move("L", [0, 0, 0], [40.0, 0, 0])
print(m.state.value, flush=True)
time.sleep(60)
"""


@pytest.mark.slow
def test_a_frozen_host_stops_the_arm_within_its_heartbeat(tmp_path):
    log = tmp_path / "motions.jsonl"
    ctl = SimController(_arms(), speed_mm_s=10.0, seed=1, motion_log=str(log))
    path = ctl.start_pty()
    host = subprocess.Popen([sys.executable, "-c", HOST, path], stdout=subprocess.PIPE, text=True,
                            cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    try:
        assert host.stdout.readline().strip() == "accepted"  # a 4 s motion has begun
        host.send_signal(signal.SIGSTOP)  # the host freezes: no more heartbeats
        deadline = time.monotonic() + 10
        while ctl.alarm != "heartbeat" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ctl.alarm == "heartbeat" and ctl.state == "alarm"
        halted = [json.loads(x) for x in log.read_text().splitlines() if '"halt"' in x]
        assert len(halted) == 1 and halted[0]["why"] == "heartbeat missed" and halted[0]["fraction"] < 0.5
        assert not ctl.executed[0].completed
    finally:
        host.send_signal(signal.SIGCONT)
        host.kill()
        host.wait()
        ctl.close()


ANSWER = "ok N0 sim protocol=3 next=7 arms=L,K projectors=L1 boot=0123abcd build=b1 heartbeat_ms=250"


def _xor_blind(body: str, a: str, b: str, c: str, d: str) -> str:
    """``body`` with ``a`` read as ``b`` and ``c`` as ``d``, each one bit off in the same
    position: an error the XOR of version 1 cannot see."""
    out = body.replace(a, b, 1).replace(c, d, 1)
    assert checksum(out.encode()) == checksum(body.encode()) and out != body
    return out


def test_the_signature_is_the_crc16_of_the_rest():
    # CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) as the standard library computes it.
    body = "N0 HELLO 3 heartbeat_ms=250"
    assert sign(body) == f"{body} crc={binascii.crc_hqx(body.encode(), 0xFFFF):04X}"
    assert signed(sign(body)) == (body, True) and signed(body) == (body, None)
    assert signed(_xor_blind(sign(body), "HELLO 3", "HELLO 1", "_ms", "_os"))[1] is False


def test_a_two_bit_error_in_hellos_answer_is_not_taken():
    """HELLO's answer travels in version 1's framing: a two-bit error its XOR misses (the
    next sequence number 7 read as 5, the boot id changed) fails the signature, and the line
    is dropped as corrupt; the handshake asks again."""
    link = ControllerLink("loop://")
    corrupt = _xor_blind(sign(ANSWER), "next=7", "next=5", "boot=0123abcd", "boot=0123abcf")
    with link._reply_cond:
        link._pending = 0
    link._dispatch(frame(corrupt, 1)[:-1])
    assert link._reply is None and link.corrupt_lines == 1 and link.protocol == 1
    link._dispatch(frame(sign(ANSWER), 1)[:-1])
    assert link._reply.fields["next"] == "7" and "crc" not in link._reply.fields and link.protocol == 3


def test_an_older_controllers_answer_is_taken_when_the_same_comes_twice(monkeypatch):
    """Versions 1 and 2 do not sign: an answer is taken once it came twice alike. A version 3
    answer downgraded on the line (protocol=3 read as 1, its signature's word spoiled) is
    thus not taken alone: the next, true answer differs from it."""
    def handshake(*answers):
        link = ControllerLink("loop://")
        replies = iter(answers)
        monkeypatch.setattr(link, "_exchange", lambda seq, line, timeout_s=None: next(replies))
        link._hello()
        return link

    v2 = parse_reply("ok N0 old protocol=2 next=4 arms=L projectors=")
    assert handshake(v2, v2).protocol == 2
    other = parse_reply("ok N0 old protocol=2 next=6 arms=L projectors=")
    assert handshake(v2, other, other).info["next"] == "6"
    downgraded = parse_reply(_xor_blind(sign(ANSWER), "protocol=3", "protocol=1", " crc=", " arc="))
    link = handshake(downgraded, parse_reply(ANSWER))  # the second as the reader passes it on: checked
    assert link.protocol == 3 and link.boot == "0123abcd"
