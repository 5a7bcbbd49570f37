"""The e-stop's own thread: the realtime byte at once, then again until confirmed.

A press returns at once, whatever the port does: the thread writes the byte (a write the
controller does not read blocks this thread, never the caller) and, until the controller
confirms (``alarm estop``), sends it again with a ``STOP`` line every period, for up to
``give_up_s`` after the last press; a byte lost on the line must not leave an arm moving.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

from hardware.line import LinkError


class EStopSender:
    """Sends one controller's e-stop until it is confirmed.

    Args:
        send_byte: Writes the realtime byte, at once (raises ``LinkError``).
        send_again: Writes the byte and a ``STOP`` line (raises ``LinkError``).
        on_error: Told each failed write, and a give-up.
        closing: Set when the link closes: the thread ends.
    """

    def __init__(self, send_byte: Callable[[], None], send_again: Callable[[], None],
                 on_error: Callable[[str], None], closing: threading.Event):
        self.confirmed: bool | None = None  # None: no e-stop sent yet; False: sent, not confirmed
        self._send_byte, self._send_again, self._on_error, self._closing = send_byte, send_again, on_error, closing
        self._generation = 0  # presses so far
        self._changed = threading.Condition()
        self._watching = False  # the thread runs (set and cleared under _changed)

    def press(self, period_s: float, give_up_s: float) -> None:
        """A press: the byte goes out from the thread now, and again each ``period_s``."""
        with self._changed:
            self._generation += 1
            self.confirmed = False
            if not self._watching:
                self._watching = True
                threading.Thread(target=self._run, args=(period_s, give_up_s), name="estop", daemon=True).start()
            self._changed.notify_all()

    def confirm(self) -> None:
        """The controller said it stopped (its ``alarm estop``)."""
        with self._changed:
            self.confirmed = True
            self._changed.notify_all()

    def _run(self, period_s: float, give_up_s: float) -> None:
        sent = 0  # the press whose byte went out
        deadline = time.monotonic() + give_up_s
        with self._changed:
            try:
                while not self._closing.is_set() and not self.confirmed:
                    generation = self._generation
                    if generation != sent:
                        sent, deadline = generation, time.monotonic() + give_up_s
                        self._unlocked(self._send_byte, "e-stop")
                    elif not self._changed.wait_for(
                            lambda: self.confirmed or self._generation != generation, period_s):
                        if time.monotonic() > deadline:
                            self._on_error(f"e-stop not confirmed by the controller within {give_up_s:.0f} s")
                            return
                        self._unlocked(self._send_again, "e-stop resend")
            finally:
                self._watching = False

    def _unlocked(self, write: Callable[[], None], what: str) -> None:
        """Run ``write`` outside the condition (the reader must be free to confirm
        meanwhile); a failure is told, and the thread goes on."""
        self._changed.release()
        try:
            write()
        except LinkError as exc:
            self._on_error(f"{what}: {exc}")
        finally:
            self._changed.acquire()
