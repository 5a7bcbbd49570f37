"""``trussalign bench --firmware``: the reference firmware's AVR build as compiled code on a
simulated ATmega2560 at 16 MHz (simavr): its flash and static RAM (avr-size), and how soon
the e-stop byte stops the step edges (cycles, in microseconds, from the pins); and, on the
host build (wall-clock time), how soon a silent host stops a motion through the heartbeat.

Targets (the firmware issue): under 64 KB of flash and 4 KB of static RAM; no step edge
later than one stepping tick (100 us) after the USART has received the ``!`` byte (one
byte time, 85 us, after its start on the line); the heartbeat stops a motion within its
period and the time to report it.
"""

from __future__ import annotations

import re
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import serial

from hardware.boards import CYCLES_PER_US, Board, build
from hardware.link import ControllerLink
from hardware.motion import MoveState
from hardware.protocol import ESTOP_BYTE, HEARTBEAT_BYTE, Command, parse_reply, unframe

TICK_US = 100.0
BYTE_US = 85.0  # one byte on the line: 10 bits at 16 MHz / 8 / (16 + 1) = 117,647 baud


def _size(elf: Path) -> dict[str, int]:
    out = subprocess.run(["avr-size", "--format=avr", "--mcu=atmega2560", str(elf)], capture_output=True,
                         text=True, check=True).stdout
    return {k: int(re.search(rf"{k}:\s+(\d+) bytes", out).group(1)) for k in ("Program", "Data")}


def _estops(board: Board, presses: int) -> list[float]:
    """Microseconds from the ``!`` byte's start on the line (the harness hands it to the
    USART, which has it one byte time later, 85 us at 117,647 baud) to the last step edge
    (0 when none came after it), over ``presses`` e-stops mid-move."""
    link = ControllerLink(board.url, reply_timeout_s=0.5)
    link.connect()
    try:
        home = link.home("L")
        link.wait(home)
        out = []
        for k in range(presses):
            q0 = link.read_status()["positions"]["L"]
            target = [6.0 * (-1) ** k, 0, 0, 0]
            move = link.move("L", [0] * 3, [0] * 3, target=target, start=q0)
            if move.state != MoveState.ACCEPTED:
                raise RuntimeError(f"MOVETO refused: {move.reason}")
            time.sleep(0.3 + 0.05 * (k % 5))  # at full speed, at several phases of the stepping tick
            link.estop()
            link.wait(move)
            p = board.pins()
            out.append(max(0, p["last_edge_cycle"] - p["estop_cycle"]) / CYCLES_PER_US)
            link.reset()
        return out
    finally:
        link.close()


def _heartbeat(board: Board) -> float:
    """Milliseconds from the host's last byte to the controller's ``alarm heartbeat``, with a
    motion running and the host silent (250 ms asked)."""
    port = serial.Serial(board.url, 115200, timeout=0.05)
    port.reset_input_buffer()
    port.write(ESTOP_BYTE)  # whatever the last run left: a known state (alarm, then RESET)
    time.sleep(0.05)
    port.write(Command(0, "HELLO", ("3", "heartbeat_ms=250")).encode(1))
    answer = b""
    deadline = time.monotonic() + 5
    while b"next=" not in answer and time.monotonic() < deadline:
        answer += port.read(4096)
    seq = int(re.search(rb"next=(\d+)", answer).group(1))  # numbers not yet used this boot

    def ask(name: str, *args: str) -> bytes:
        nonlocal seq
        port.write(Command(seq, name, args).encode(3))
        seq += 1
        return f"done N{seq - 1}".encode()

    ask("RESET")
    done = ask("HOME", "L")
    got = b""
    deadline = time.monotonic() + 10
    while done not in got and time.monotonic() < deadline:  # homing: the heartbeat kept up meanwhile
        port.write(HEARTBEAT_BYTE)
        got += port.read(4096)
    ask("MOVETO", "L", "6.000000,0,0,0", "FROM", "0,0,0,0", "TOL", "0.01", "0.01")
    silent_from = time.monotonic()
    buf = b""
    while time.monotonic() < silent_from + 5:
        buf += port.read(4096)
        for line in buf.split(b"\n"):
            try:
                reply = parse_reply(unframe(line, 3))
            except ValueError:
                continue
            if reply.kind == "alarm" and reply.text == "heartbeat":
                port.close()
                return (time.monotonic() - silent_from) * 1000
    port.close()
    return float("nan")


def firmware_bench(presses: int = 20) -> tuple[str, bool]:
    builds = build()
    size = _size(builds.elf)
    with tempfile.TemporaryDirectory() as tmp:
        board = Board("avr", builds, Path(tmp) / "pins.bin")
        try:
            lat = _estops(board, presses)
        finally:
            board.close()
        # The heartbeat in wall-clock time, which the host build keeps (simavr runs the AVR
        # slower than real time while it steps: its clock is not the host's then).
        host = Board("host", builds, Path(tmp) / "host-pins.bin")
        try:
            hb = [_heartbeat(host) for _ in range(5)]
        finally:
            host.close()
    rows = [f"{'measure':<46}  {'result':<32}  target     ok", f"{'-' * 46}  {'-' * 32}  ---------  ---"]

    def row(what, result, target, ok):
        rows.append(f"{what:<46}  {result:<32}  {target:<9}  {'yes' if ok else 'NO'}")

    row("flash (avr-size, ATmega2560)", f"{size['Program']} bytes", "< 65536", size["Program"] < 65536)
    row("static RAM (.data + .bss + .noinit)", f"{size['Data']} bytes", "< 4096", size["Data"] < 4096)
    row(f"e-stop byte's start to last step edge ({presses})",
        f"median {np.median(lat):.1f} us, max {max(lat):.1f} us", f"<= {BYTE_US + TICK_US:.0f} us",
        max(lat) <= BYTE_US + TICK_US)
    after = [max(0.0, x - BYTE_US) for x in lat]
    row("  of which after the USART has the byte", f"median {np.median(after):.1f} us, max {max(after):.1f} us",
        f"<= {TICK_US:.0f} us", max(after) <= TICK_US)
    row("silent host to alarm heartbeat (250 ms, 5)", f"median {np.median(hb):.0f} ms, max {max(hb):.0f} ms",
        "<= 300", max(hb) <= 300)
    return "\n".join(rows), all(r.endswith("yes") for r in rows[2:])
