"""The reference firmware (hardware/firmware/) as a process on this machine: its host build
(the portable core on a pseudo-terminal, ASan and UBSan on) or its AVR build on a simulated
ATmega2560 (the simavr harness of tests/firmware/, a separate program: simavr is GPL-3 and
is never linked into the station). Either is reached at its pty like a board on
``/dev/ttyACM0``; its pins file (hardware/firmware/board/pins.h) holds the mechanism's
real position, the step edges counted and the inputs a test or a bench drives.

``trussalign sim --firmware host`` runs the host build for anyone to try without a board.
"""

from __future__ import annotations

import signal
import struct
import subprocess
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "hardware" / "firmware"
HARNESS = ROOT / "tests" / "firmware"
PINS = struct.Struct("<4i4I4I8I")  # board/pins.h's pins_t
_FIELD = {"hardstop": 12, "reset": 19}
CYCLES_PER_US = 16  # the ATmega2560 at 16 MHz


class BuildError(RuntimeError):
    """``make`` failed; the message has its output."""


@dataclass(frozen=True)
class Builds:
    host: Path  # the host build's program
    elf: Path  # the AVR build
    harness: Path  # the simavr harness


def build(out: Path | None = None) -> Builds:
    """``make -C hardware/firmware`` (both targets) and the harness, into ``out`` (default:
    each one's own build/ folder).

    Raises:
        BuildError: a compiler or library missing, or the code does not build.
    """
    args = [] if out is None else [f"B={out}"]
    for folder in (FIRMWARE, HARNESS):
        done = subprocess.run(["make", "-s", "-C", str(folder), *args], capture_output=True, text=True)
        if done.returncode:
            raise BuildError(f"make -C {folder} failed (Debian: gcc-avr avr-libc libsimavr-dev libelf-dev):\n"
                             f"{done.stdout}{done.stderr}")
    fw, harness = (out, out) if out is not None else (FIRMWARE / "build", HARNESS / "build")
    return Builds(fw / "host/trussalign-fw-host", fw / "avr/trussalign-fw.elf", harness / "harness")


class Board:
    """A running build of the firmware and its pins.

    Args:
        kind: ``host`` or ``avr``.
        builds: What ``build`` made.
        pins_path: The pins file (created with the mechanism at ``start``, in steps).
        drop_rx: Probability that a received line loses one byte (a noisy line).
    """

    def __init__(self, kind: str, builds: Builds, pins_path: Path, *, start=(800, 300, 400, 200),
                 drop_rx: float = 0.0):
        if kind not in ("host", "avr"):
            raise ValueError(f"firmware build {kind!r}: expected host or avr")
        self.kind = kind
        self.pins_path = Path(pins_path)
        self.pins_path.write_bytes(PINS.pack(*start, *([0] * 16)))
        cmd = [str(builds.host)] if kind == "host" else [str(builds.harness), str(builds.elf)]
        cmd += ["--pins", str(self.pins_path)] + (["--drop-rx", str(drop_rx)] if drop_rx else [])
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.url = self.proc.stdout.readline().strip()
        if not self.url.startswith("/dev/"):
            self.proc.kill()
            raise BuildError(f"{cmd[0]} did not start: {self.proc.communicate()[1][-2000:]}")

    def pins(self) -> dict:
        """The mechanism (steps), the step edges by direction, the projector outputs (a bit
        each), the camera trigger's pulses, and (AVR) the cycles of the last step edge and
        of the last ``!`` byte reaching the USART."""
        v = PINS.unpack(self.pins_path.read_bytes()[:PINS.size])
        return {"mechanism": v[0:4], "edges_up": v[4:8], "edges_down": v[8:12], "projectors": v[13],
                "triggers": v[14], "last_edge_cycle": v[15] | v[16] << 32, "estop_cycle": v[17] | v[18] << 32}

    def set_pin(self, field: str, value: int) -> None:
        """Drive an input: ``hardstop`` (1: the stop loop open) or ``reset`` (1: pulse it)."""
        index = _FIELD[field]
        with open(self.pins_path, "r+b") as f:  # in place: the controller maps this file
            f.seek(index * 4)
            f.write(struct.pack("<I", value))

    def restart(self) -> None:
        """A real restart: the host build's (SIGUSR1: its state anew, the port kept, as behind
        a USB-serial chip) or the AVR's reset line."""
        if self.kind == "host":
            self.proc.send_signal(signal.SIGUSR1)
        else:
            self.set_pin("reset", 1)

    def close(self) -> str:
        """Stop it; returns what it said on stderr (ASan and UBSan report there)."""
        self.proc.terminate()
        try:
            return self.proc.communicate(timeout=10)[1]
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.communicate()[1]
