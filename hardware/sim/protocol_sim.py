"""pyserial's URL handler for ``sim://NAME``: the pseudo-terminal of the simulated
controller of that name, running in this process, opened as a native serial port (its
path now: a simulated restart replaces it, as a USB device re-enumerating would).

pyserial finds it through ``serial.protocol_handler_packages`` (``hardware.sim`` adds
itself on import), as it finds ``socket://`` or ``loop://``; the link takes a URL and knows
nothing of the simulation.
"""

from __future__ import annotations

import serial


def serial_class_for_url(url: str) -> tuple[str, type[serial.Serial]]:
    from hardware.sim.station import running

    return running(url).pty_path, serial.Serial
