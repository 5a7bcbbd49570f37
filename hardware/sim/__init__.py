"""The simulated station, in one place, behind the same interfaces as the real devices:
arms (``arms.py``), controller (``controller.py``, the protocol of PROTOCOL.md on a
pseudo-terminal), camera (``camera.py``), and their wiring (``station.py``), reached at the
serial URL ``sim://`` (``protocol_sim.py``)."""

import serial

from hardware.sim.station import DEFAULT_T_CAM_BASE, SimStation, beam_frame, running, start_sim_station

if __name__ not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(__name__)

__all__ = ["DEFAULT_T_CAM_BASE", "SimStation", "beam_frame", "running", "start_sim_station"]
