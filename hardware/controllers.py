"""Every arm's controller behind the one interface the approval loop talks to.

A station has one controller for both arms (``[serial] url``) or one per arm (``[arms.L]
controller``): a serial controller of PROTOCOL.md (``ControllerLink``: ``/dev/tty*``,
``socket://``, ``sim://NAME``) or a Universal Robots arm (``ur://HOST``,
``hardware/ur.py``). ``Controllers`` routes each arm's moves to its controller, fans the
e-stop out to all of them at once, and reports each one; the loop does not know which
kind it drives.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from hardware.line import LinkError
from hardware.motion import Move, MoveState
from vision.positioner import ArmModel


class Controller(Protocol):
    """What the station needs of one controller (``ControllerLink`` and ``URController``)."""

    url: str
    alarm: str | None
    estop_confirmed: bool | None
    restart: str | None
    unresponsive: str  # why it is taken as not answering (its liveness), or ""
    models: dict[str, ArmModel]
    homed: dict[str, bool]
    last_error: str

    @property
    def arms(self) -> list[str]: ...

    @property
    def projectors(self) -> list[str]: ...

    @property
    def connected(self) -> bool: ...

    def connect(self) -> dict: ...

    def close(self) -> None: ...

    def move(self, arm: str, rotvec_deg, translation_mm, *, target=None, start=None,
             tol: tuple[float, float] = (1e-3, 1e-3)) -> Move: ...

    def home(self, arm: str) -> Move: ...

    def wait(self, move: Move, timeout_s: float | None = None) -> MoveState: ...

    def position(self, arm: str) -> np.ndarray: ...

    def read_status(self) -> dict: ...

    def query(self, seq: int) -> str | None: ...

    def set_projector(self, name: str, on: bool) -> dict[str, int]: ...

    def stop(self) -> None: ...

    def reset(self) -> None: ...

    def estop(self) -> None: ...

    def acknowledge_restart(self) -> None: ...

    def describe(self) -> dict: ...


_STATE_ORDER = {"alarm": 0, "moving": 1, "idle": 2}


class Controllers:
    """The station's controllers, each serving the arms it says it drives.

    Args:
        controllers: Each controller, with the arms the config gives it.
    """

    def __init__(self, controllers: list[tuple[Controller, tuple[str, ...]]]):
        self.controllers = [c for c, _ in controllers]
        self._wanted = {id(c): arms for c, arms in controllers}
        self._by_arm: dict[str, Controller] = {}

    # ----- lifecycle ---------------------------------------------------------------
    def connect(self) -> None:
        """Connect each controller; each must drive the arms the config gives it.

        Raises:
            LinkError: a controller did not answer, or does not drive an arm given it
                (named); those already connected are closed.
        """
        done = []
        try:
            for c in self.controllers:
                c.connect()
                done.append(c)
                for arm in self._wanted[id(c)]:
                    if arm not in c.arms:
                        raise LinkError(f"controller {c.url} drives arms {', '.join(c.arms) or 'none'}, "
                                        f"not arm {arm} (arms.{arm}.controller)")
                    self._by_arm[arm] = c
            # The arms no section names go to the controller that drives them; two that
            # both do leave it ambiguous.
            for c in self.controllers:
                for arm in c.arms:
                    owner = self._by_arm.get(arm)
                    if owner is None:
                        self._by_arm[arm] = c
                    elif owner is not c and arm not in self._wanted[id(owner)]:
                        raise LinkError(f"arm {arm} is driven by both {owner.url} and {c.url}: "
                                        f"name its controller in [arms.{arm}] controller")
        except BaseException:
            for c in done:
                c.close()
            raise

    def close(self) -> None:
        for c in self.controllers:
            c.close()

    # ----- what is driven ---------------------------------------------------------------
    @property
    def arms(self) -> list[str]:
        return list(self._by_arm)

    @property
    def projectors(self) -> list[str]:
        return [p for c in self.controllers for p in c.projectors]

    def controller_of(self, arm: str) -> Controller:
        """The controller of ``arm``.

        Raises:
            KeyError: no controller drives it.
        """
        return self._by_arm[arm]

    @property
    def models(self) -> dict[str, ArmModel]:
        return {arm: c.models[arm] for arm, c in self._by_arm.items()}

    def position(self, arm: str) -> np.ndarray:
        return self._by_arm[arm].position(arm)

    def homed(self, arm: str) -> bool:
        c = self._by_arm[arm]
        return c.homed.get(arm, True)

    # ----- motion ---------------------------------------------------------------------
    def move(self, arm: str, rotvec_deg, translation_mm, **kwargs) -> Move:
        return self._by_arm[arm].move(arm, rotvec_deg, translation_mm, **kwargs)

    def home(self, arm: str) -> Move:
        return self._by_arm[arm].home(arm)

    def wait(self, move: Move, timeout_s: float | None = None) -> MoveState:
        return self._by_arm[move.arm].wait(move, timeout_s)

    def query(self, seq: int, arm: str) -> str | None:
        return self._by_arm[arm].query(seq)

    def stop(self) -> None:
        """STOP on every controller; the first failure is raised after all were tried."""
        self._each(lambda c: c.stop())

    def reset(self) -> None:
        self._each(lambda c: c.reset())

    def estop(self) -> None:
        """The e-stop to every controller at once (each writes its stop byte straight
        away); a controller that could not be written to is named after all were tried."""
        self._each(lambda c: c.estop())

    def _each(self, action) -> None:
        failed = []
        for c in self.controllers:
            try:
                action(c)
            except LinkError as exc:
                failed.append(str(exc))
        if failed:
            raise LinkError("; ".join(failed))

    @property
    def estop_confirmed(self) -> bool | None:
        """None before any e-stop; True once every controller confirmed the last one."""
        states = [c.estop_confirmed for c in self.controllers]
        if all(s is None for s in states):
            return None
        return all(s is True for s in states)

    def unconfirmed(self) -> list[str]:
        """The controllers that have not confirmed the e-stop sent them."""
        return [c.url for c in self.controllers if c.estop_confirmed is False]

    # ----- status --------------------------------------------------------------------------
    def read_status(self) -> dict:
        """Every controller's STATUS merged: the worst state, the first alarm, every arm's
        position, pose and homed state, every projector."""
        merged = {"state": "idle", "alarm": None, "poses": {}, "positions": {}, "homed": {}, "projectors": {},
                  "queue": 0}
        for c in self.controllers:
            s = c.read_status()
            if _STATE_ORDER.get(s["state"], 0) < _STATE_ORDER[merged["state"]]:
                merged["state"] = s["state"]
            merged["alarm"] = merged["alarm"] or s["alarm"]
            merged["queue"] += s.get("queue", 0)
            for key in ("poses", "positions", "homed", "projectors"):
                merged[key].update(s.get(key, {}))
        return merged

    def set_projector(self, name: str, on: bool) -> dict[str, int]:
        """Switch a projector on the controller that has it (the first, if none says)."""
        owner = next((c for c in self.controllers if name in c.projectors), self.controllers[0])
        return owner.set_projector(name, on)

    def trigger(self, period_ms: int) -> None:
        """Pulse the camera trigger output of the controller of the projectors (the first
        that has any) every ``period_ms`` (0: off)."""
        owner = next((c for c in self.controllers if c.projectors), self.controllers[0])
        if not hasattr(owner, "trigger"):
            raise LinkError(f"camera.trigger = \"hardware\": controller {owner.url} has no trigger output")
        owner.trigger(period_ms)

    @property
    def restart(self) -> str | None:
        """Why the station must fault: the controllers that restarted, or None."""
        why = [c.restart for c in self.controllers if c.restart]
        return "; ".join(why) if why else None

    @property
    def unresponsive(self) -> str:
        """The controllers that do not answer, each said, or ""."""
        return "; ".join(c.unresponsive for c in self.controllers if c.unresponsive)

    def acknowledge_restart(self) -> None:
        for c in self.controllers:
            c.acknowledge_restart()

    @property
    def connected(self) -> bool:
        return all(c.connected for c in self.controllers)

    @property
    def alarm(self) -> str | None:
        return next((c.alarm for c in self.controllers if c.alarm), None)

    def status(self) -> dict:
        """Their part of ``/status``: every controller together (``serial``), each
        (``controllers``), and the e-stop's confirmation."""
        each = [c.describe() for c in self.controllers]
        return {"serial": {"url": ", ".join(c["url"] for c in each), "connected": self.connected, "alarm": self.alarm,
                           "reconnects": sum(c["reconnects"] for c in each),
                           "last_error": "; ".join(c["last_error"] for c in each if c["last_error"]),
                           "corrupt_lines": sum(c["corrupt_lines"] for c in each)},
                "controllers": each, "estop_confirmed": self.estop_confirmed, "estop_unconfirmed": self.unconfirmed()}
