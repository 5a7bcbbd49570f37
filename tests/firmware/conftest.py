"""The three controllers the host's tests run against: the Python simulator, the firmware's
host build (a process on a pty, ASan and UBSan on) and its AVR build (the ELF on a
simulated ATmega2560 under simavr, tests/firmware/harness.c), each a gonio4 positioner.
The firmware is built once per run, from the tree, into the run's own folder; the Debian
packages it needs are installed with apt-get when they are missing (as the browser test
does for Chromium)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from hardware.boards import Board, Builds, build
from hardware.link import ControllerLink
from hardware.sim.arms import SimArms
from hardware.sim.controller import SimController
from tests.apt import apt_install
from vision.geometry import Transform

PACKAGES = ("gcc-avr", "avr-libc", "libsimavr-dev", "libelf-dev")


def _ensure_packages() -> None:
    files = ("/usr/lib/avr/include/avr/io.h", "/usr/include/simavr/sim_avr.h", "/usr/include/libelf.h")
    if not (shutil.which("avr-gcc") and all(Path(f).exists() for f in files)):
        apt_install(PACKAGES, "the firmware tests (its AVR toolchain and simavr)")


@pytest.fixture(scope="session")
def builds(tmp_path_factory) -> Builds:
    """``make -C hardware/firmware`` (both targets) and the simavr harness, once."""
    _ensure_packages()
    return build(tmp_path_factory.mktemp("firmware"))


class Rig:
    """One controller of arm L: the simulator, or a build of the firmware and its pins."""

    def __init__(self, kind: str, builds: Builds, tmp: Path, *, drop_rx=0.0):
        self.kind = kind
        self.sim = self.board = None
        if kind == "sim":
            arms = SimArms({"L": Transform.identity()}, {"L": Transform.identity()}, radius_mm=25, length_mm=380)
            self.sim = SimController(arms, seed=1, arm_kind="joint", serves=("L",), projectors=("L1", "L2"))
            self.sim.faults.drop_rx = drop_rx
            self.sim.faults.restart_keeps_port = True
            self.url = self.sim.start_pty()
        else:
            self.board = Board(kind, builds, tmp / "pins.bin", drop_rx=drop_rx)
            self.url = self.board.url

    def pins(self) -> dict | None:
        """What is true at the firmware's pins (None for the simulator, which has none)."""
        return None if self.board is None else self.board.pins()

    def set_pin(self, field: str, value: int) -> None:
        self.board.set_pin(field, value)

    def restart(self) -> None:
        """A real restart: the simulator's, the host build's, the AVR's reset line."""
        if self.sim is not None:
            self.sim.restart()
        else:
            self.board.restart()

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
        else:
            err = self.board.close()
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
