"""``[camera] background_subtraction = "auto"``: dark frames when they help, not otherwise.

A lit/dark pair halves the measured rate, so the station takes dark frames only on evidence
that they help, and stops on evidence that they do not:

- **on** when a beam is refused for a reason a dark frame may cure (its remedy names one:
  texture or dirt under a stripe, a glint, room light; ``vision.measure.DARK_FRAME``),
  while the station measures the beams (not during a calibration's captures or a move);
- **off** when, over ``QUIET_PAIRS`` pairs, the room's light under the stripes stays below
  ``AMBIENT_SHARE`` of the stripes' own (``hardware.lighting.ambient_share``): in a dark
  room a dark frame divides out nothing. Off for that reason, it is not tried again for
  ``RETRY_S`` (the refusal stands, naming its remedy: room light and a dark frame).

``why`` says which, and since when; ``/status`` and the page show it.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Callable

from app.frames import MeasuredFrame
from hardware.lighting import LitFrames, ambient_share
from vision.measure import DARK_FRAME
from vision.results import short_reason

QUIET_PAIRS = 10  # pairs with no room light under the stripes before the dark frames stop
AMBIENT_SHARE = 0.03  # room light under the stripes below this share of theirs: nothing to divide out
RETRY_S = 60.0  # after stopping for a dark room, dark frames are not tried again before this


class AutoDark:
    """Switches ``frames``' background subtraction by the evidence of each measured frame
    (a subscriber of the frame pipeline: on the frame thread, as ``LitFrames.read``)."""

    name = "dark frames"

    def __init__(self, frames: LitFrames, idle: Callable[[MeasuredFrame], bool] = lambda measured: True,
                 clock: Callable[[], float] = time.monotonic):
        self.frames = frames
        # Whether the frame shows the station measuring the beams (not a calibration's
        # board, even one still in the camera's queue once the capture ended; not a move).
        self.idle = idle
        self.clock = clock
        self._shares: deque[float] = deque(maxlen=QUIET_PAIRS)
        self._stopped_at = -math.inf
        frames.background_why = "auto: off until a beam needs them"

    def on_frame(self, measured: MeasuredFrame) -> None:
        m, frame = measured.measurement, measured.frame
        if not self.frames.background:
            if m is None or not self.idle(measured) or self.clock() - self._stopped_at < RETRY_S:
                return
            curable = next((b for b in m.beams if not b.found and DARK_FRAME in (b.reason or "")), None)
            if curable is not None:
                self.frames.background = True
                self._shares.clear()
                self.frames.background_why = (f"auto: on since frame {measured.frame_id}: beam {curable.label} "
                                              f"{short_reason(curable.reason)}, which a dark frame may cure")
            return
        if frame is None or frame.dark is None:
            return
        self._shares.append(ambient_share(frame.image, frame.dark))
        if len(self._shares) == QUIET_PAIRS and max(self._shares) < AMBIENT_SHARE:
            self.frames.background = False
            self._stopped_at = self.clock()
            self.frames.background_why = (
                f"auto: off since frame {measured.frame_id}: the room's light under the stripes is at most "
                f"{100 * max(self._shares):.1f} % of theirs, so a dark frame divides out nothing (a textured "
                f"beam needs room light and a dark frame); tried again after {RETRY_S:.0f} s")
