"""The three controllers the host's tests run against: the Python simulator, the firmware's
host build (a process on a pty, ASan and UBSan on) and its AVR build (the ELF on a
simulated ATmega2560 under simavr, tests/firmware/harness.c), each a gonio4 positioner.
The firmware is built once per run, from the tree, into the run's own folder; the Debian
packages it needs are installed with apt-get when they are missing (as the browser test
does for Chromium)."""

from __future__ import annotations

import os
import shutil
import signal
import struct
import subprocess
from pathlib import Path

import pytest

from hardware.link import ControllerLink
from hardware.sim.arms import SimArms
from hardware.sim.controller import SimController
from vision.geometry import Transform

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("gcc-avr", "avr-libc", "libsimavr-dev", "libelf-dev")
PINS = struct.Struct("<4i4I4I8I")  # hardware/firmware/board/pins.h
FIELDS = ("mechanism", "edges_up", "edges_down")


def _ensure_packages() -> None:
    files = ("/usr/lib/avr/include/avr/io.h", "/usr/include/simavr/sim_avr.h", "/usr/include/libelf.h")
    if shutil.which("avr-gcc") and all(Path(f).exists() for f in files):
        return
    if shutil.which("apt-get") is None or os.geteuid() != 0:
        pytest.fail(f"the firmware's toolchain is missing and cannot be installed here (apt-get as root): {PACKAGES}")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run(["apt-get", "update", "-qq"], check=True, env=env)
    subprocess.run(["apt-get", "install", "-y", "-qq", *PACKAGES], check=True, env=env)


@pytest.fixture(scope="session")
def builds(tmp_path_factory) -> dict[str, Path]:
    """``make -C hardware/firmware`` (both targets) and the simavr harness, once."""
    _ensure_packages()
    out = tmp_path_factory.mktemp("firmware")
    for folder in (ROOT / "hardware/firmware", ROOT / "tests/firmware"):
        done = subprocess.run(["make", "-s", "-C", str(folder), f"B={out}"], capture_output=True, text=True)
        assert done.returncode == 0, done.stdout + done.stderr
    return {"host": out / "host/trussalign-fw-host", "elf": out / "avr/trussalign-fw.elf", "harness": out / "harness"}


class Rig:
    """One controller of arm L, and what is true at its pins."""

    def __init__(self, kind: str, builds: dict[str, Path], tmp: Path, *, start=(800, 300, 400, 200), drop_rx=0.0):
        self.kind = kind
        self.sim = None
        self.proc = None
        if kind == "sim":
            arms = SimArms({"L": Transform.identity()}, {"L": Transform.identity()}, radius_mm=25, length_mm=380)
            self.sim = SimController(arms, seed=1, arm_kind="joint", serves=("L",), projectors=("L1", "L2"))
            self.sim.faults.drop_rx = drop_rx
            self.sim.faults.restart_keeps_port = True
            self.url = self.sim.start_pty()
            return
        self.pins_path = tmp / "pins.bin"
        self.pins_path.write_bytes(PINS.pack(*start, *([0] * 16)))
        cmd = [str(builds["host"])] if kind == "host" else [str(builds["harness"]), str(builds["elf"])]
        cmd += ["--pins", str(self.pins_path)] + (["--drop-rx", str(drop_rx)] if drop_rx else [])
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.url = self.proc.stdout.readline().strip()
        assert self.url.startswith("/dev/"), self.proc.stderr.read() if self.proc.poll() is not None else self.url

    def pins(self) -> dict[str, tuple[int, ...]] | None:
        """The mechanism's position (steps) and the step edges counted, by direction."""
        if self.sim is not None:
            return None
        v = PINS.unpack(self.pins_path.read_bytes()[:PINS.size])
        return {"mechanism": v[0:4], "edges_up": v[4:8], "edges_down": v[8:12], "last_edge_cycle": v[15] | v[16] << 32,
                "estop_cycle": v[17] | v[18] << 32}

    def set_pin(self, field: str, value: int) -> None:
        index = {"hardstop": 12, "reset": 19}[field]
        raw = bytearray(self.pins_path.read_bytes())
        struct.pack_into("<I", raw, index * 4, value)
        with open(self.pins_path, "r+b") as f:  # in place: the controller maps this file
            f.seek(index * 4)
            f.write(raw[index * 4:index * 4 + 4])

    def restart(self) -> None:
        """A real restart: the simulator's, the host build's (SIGUSR1), the AVR's reset line."""
        if self.kind == "sim":
            self.sim.restart()
        elif self.kind == "host":
            self.proc.send_signal(signal.SIGUSR1)
        else:
            self.set_pin("reset", 1)

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
        if self.proc is not None:
            self.proc.terminate()
            try:
                _, err = self.proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                _, err = self.proc.communicate()
            # ASan and UBSan report on stderr; a clean run says nothing of them.
            assert "Sanitizer" not in err and "runtime error" not in err, err


KINDS = [pytest.param("sim"), pytest.param("host"), pytest.param("avr", marks=pytest.mark.slow)]


@pytest.fixture(params=KINDS)
def rig(request, builds, tmp_path):
    r = Rig(request.param, builds, tmp_path)
    link = ControllerLink(r.url, reply_timeout_s=0.3)
    link.connect()
    yield r, link
    link.close()
    r.close()
