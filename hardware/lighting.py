"""Which projectors were lit while a frame was exposed, by evidence, not by order.

A camera does not expose the frame it is asked for when it is asked: a free-running
camera keeps a queue of frames exposed earlier (V4L2 four), and a projector takes some
milliseconds to switch after its controller confirmed. ``Lighting`` keeps the timeline of
the projectors' switches, each with the window in which its light was uncertain: from
the command until the controller confirmed it plus the projectors' longest switching time
(``[projectors] latency_ms``). A frame is labelled with what was lit during its whole
exposure from the best evidence it carries:

1. the controller's trigger pulse it was exposed on (``Frame.trigger``, a hardware
   trigger from the controller), against the exposure counter the controller answered at
   each switch (protocol 3's ``PROJ ... exposures=<n>``);
2. else the bounds of its exposure on the host's monotonic clock (``Frame.exposed``: a
   camera's timestamp, a software trigger's time, or the read time less the camera's
   queue), against the switch's window.

A frame whose exposure may have overlapped a switch is uncertain: ``LitFrames`` drops it,
never measures it, and counts it. With background subtraction it alternates lit and dark
frames, pairs each lit frame with the next certainly dark one, and checks the pair from
its pixels too: a pair whose stripe light (lit minus dark) is far below the recent pairs'
(a dark frame that carries stripe light, a lit one exposed across a switch) is dropped.

The configured latency is a belief; the first pairs test it. They are taken well clear of
the switches (``REFERENCE_MARGIN_S``), and every frame seen in between is judged from its
pixels against the two. The last one still carrying the old light, or part of it, began
``late`` after the controller's confirmation (in the timeline's own terms: exposure start,
or trigger pulses); the first after it with the new light all through began ``switched``
after it: the projectors took longer than the one and at most the other. Over the
switches, the shortest ``switched`` bounds a steady latency from above (the latest
``late`` from below; when they cross, the latency is not steady and the longest
``switched`` bounds it). The timeline uses that bound, or the configured latency when it is
longer; ``status`` says all of them.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Callable, Iterator

import cv2
import numpy as np

from hardware.camera import CameraError, CameraSource, Frame

HISTORY = 32  # switches kept: a frame exposed before the oldest is uncertain
BRIGHTNESS_WINDOW = 15  # pairs whose stripe light the brightness check compares with
BRIGHTNESS_FLOOR = 0.6  # a pair with less stripe light than this of the recent median is dropped
STRIPE_LEVEL = 12  # grey levels of lit minus dark that count as stripe light
REFERENCE_MARGIN_S = 0.5  # the brightness check's first pairs: this much clear of each switch
REFERENCE_RETAKE = 8  # pairs refused in a row after which the reference is taken anew
SWITCHED_SHARE = 0.02  # a frame within this share of the stripe light of its new state has switched


@dataclass(frozen=True)
class Switch:
    """One confirmed change of the projectors.

    Attributes:
        state: The projectors lit after it.
        start: Monotonic time the first command was sent.
        settled: Monotonic time from which ``state`` certainly holds (confirmed plus latency).
        confirmed: Monotonic time the controller had confirmed the last command.
        pulses: ``(first, last)`` trigger counts the controller answered at its commands,
            or None when it did not (protocol 1 and 2).
    """

    state: frozenset[str]
    start: float
    settled: float
    confirmed: float = math.inf
    pulses: tuple[int, int] | None = None


class Lighting:
    """The projectors' switches, and what was lit when.

    Args:
        switch: Switches one projector (``name, on``) and returns what the controller
            answered of it (``exposures``, the trigger's counter), e.g.
            ``Controllers.set_projector``.
        names: The projectors this station switches.
        latency_s: The longest a projector takes to switch after the controller confirmed,
            as configured; a longer one measured (``measured``) takes its place.
        trigger_period_s: The controller's trigger period, when it triggers the camera.
    """

    def __init__(self, switch: Callable[[str, bool], dict], names: frozenset[str], *, latency_s: float,
                 trigger_period_s: float | None = None):
        if not math.isfinite(latency_s) or latency_s < 0:
            raise ValueError(f"latency_s: expected a finite number >= 0, got {latency_s!r}")
        self._switch = switch
        self.names = frozenset(names)
        self.latency_s = latency_s
        self.configured_s = latency_s
        self.measured_s: float | None = None  # the longest the switches take, at most
        self.late_s: float | None = None  # the latest after a confirmation a frame still carried the old light
        self._switched: deque[float] = deque(maxlen=HISTORY)  # each measured switch's ``switched``
        self.trigger_period_s = trigger_period_s
        self._history: deque[Switch] = deque(maxlen=HISTORY)
        self._lock = threading.Lock()
        self._holder = ""
        self._switching = threading.Lock()  # one switch at a time, and a hold never begins mid-switch

    @property
    def state(self) -> frozenset[str] | None:
        """The projectors lit now (None before the first switch)."""
        with self._lock:
            return self._history[-1].state if self._history else None

    @property
    def settled(self) -> float:
        """Monotonic time from which the present state certainly holds."""
        with self._lock:
            return self._history[-1].settled if self._history else math.inf

    @property
    def held(self) -> str:
        """Who holds the projectors (a calibration capture), or ""."""
        return self._holder

    def set(self, on: frozenset[str], *, unless_held: bool = False) -> Switch | None:
        """Switch the projectors to ``on`` (the others off); returns the switch once confirmed,
        or, ``unless_held``, None without switching while someone holds them (``hold``).

        A switch that fails half-way leaves the state unknown until the next one: every
        frame after its start is uncertain.
        """
        on = frozenset(on) & self.names
        with self._switching:
            if unless_held and self._holder:
                return None
            start = time.monotonic()
            with self._lock:
                # Until confirmed, everything from now on is uncertain.
                self._history.append(Switch(frozenset(), start, math.inf))
            counts = []
            for name in sorted(self.names):
                answer = self._switch(name, name in on) or {}
                if "exposures" in answer:
                    counts.append(int(answer["exposures"]))
            confirmed = time.monotonic()
            pulses = (min(counts), max(counts)) if len(counts) == len(self.names) else None
            switch = Switch(on, start, confirmed + self.latency_s, confirmed, pulses)
            with self._lock:
                self._history[-1] = switch
            return switch

    @contextmanager
    def hold(self, who: str) -> Iterator["Lighting"]:
        """The projectors belong to ``who`` (a calibration capture) until the block ends:
        background subtraction leaves them alone meanwhile (it switches ``unless_held``,
        and a hold begins only between two switches)."""
        with self._switching:
            self._holder = who
        try:
            yield self
        finally:
            self._holder = ""

    def lit(self, frame: Frame, margin_s: float = 0.0) -> frozenset[str] | None:
        """What was lit during the whole exposure of ``frame``; None when not certain.

        ``margin_s`` widens each switch's uncertain window (a first reference pair, taken
        well clear of the switches)."""
        with self._lock:
            history = list(self._history)
        if not history:
            return None
        if frame.trigger is not None and self.trigger_period_s and all(s.pulses for s in history):
            return self._by_trigger(frame, history, margin_s)
        if frame.exposed is not None:
            return self._by_time(frame.exposed, history, margin_s)
        return None

    def shown(self, switch: Switch, frame: Frame) -> float | None:
        """How long after ``switch`` was confirmed ``frame`` began, in the timeline's terms:
        the latency under which the timeline would call it certain (trigger pulses, or its
        exposure start); negative for a frame begun before. None when the frame carries no
        evidence to tell."""
        period = self.trigger_period_s
        if frame.trigger is not None and period and switch.pulses:
            return (frame.trigger - switch.pulses[1] - 1) * period
        if frame.exposed is not None and math.isfinite(frame.exposed[0]) and math.isfinite(switch.confirmed):
            return frame.exposed[0] - switch.confirmed
        return None

    def measured(self, late_s: float | None, switched_s: float) -> None:
        """What a switch showed: a frame that began ``late_s`` after the confirmation still
        carried the old light (None: none did), one that began ``switched_s`` after it the
        new light all through; the timeline takes the bound of them all (module docstring)."""
        with self._lock:
            self._switched.append(switched_s)
            if late_s is not None:
                self.late_s = max(self.late_s if self.late_s is not None else -math.inf, late_s)
            bound = min(self._switched)
            if self.late_s is not None and self.late_s >= bound:
                bound = max(self._switched)  # not steady: the longest a switch took
            self.measured_s = bound
            self.latency_s = max(self.configured_s, bound)

    def status(self) -> dict:
        """The projectors' latency: configured, measured (its bound from above, and from below
        the latest a frame still carried the old light: None until the first pairs), used."""
        ms = lambda s: None if s is None else round(s * 1000.0, 1)  # noqa: E731
        return {"configured_ms": ms(self.configured_s), "measured_ms": ms(self.measured_s),
                "late_ms": ms(self.late_s), "used_ms": ms(self.latency_s)}

    def _by_time(self, exposed: tuple[float, float], history: list[Switch], margin_s: float) -> frozenset[str] | None:
        a, b = exposed
        if not (math.isfinite(a) and math.isfinite(b)) or b < a:
            return None
        before: frozenset[str] | None = None  # unknown before the oldest switch kept
        for s in history:
            if b < s.start:
                return before
            if a < s.settled + margin_s:
                return None
            before = s.state
        return before

    def _by_trigger(self, frame: Frame, history: list[Switch], margin_s: float) -> frozenset[str] | None:
        period = self.trigger_period_s
        k = frame.trigger
        exposure = frame.exposed[1] - frame.exposed[0] if frame.exposed else period
        # Pulse k is certainly before a switch answered at count n when its exposure ended
        # before the switch began: k <= first - ceil(exposure / period); certainly after
        # it once a whole latency has passed since: k >= last + 1 + ceil(latency / period).
        ahead = math.ceil(max(exposure, 0.0) / period - 1e-9)
        after = 1 + math.ceil((self.latency_s + margin_s) / period - 1e-9)
        before: frozenset[str] | None = None
        for s in history:
            first, last = s.pulses
            if k <= first - ahead:
                return before
            if k < last + after:
                return None
            before = s.state
        return before


def stripe_light(lit: np.ndarray, dark: np.ndarray) -> float:
    """The stripe light of a lit/dark pair: the sum of lit minus dark over the pixels where
    it exceeds ``STRIPE_LEVEL`` grey levels (what the projectors added)."""
    diff, mask = _stripe_pixels(lit, dark)
    return float(cv2.mean(diff, mask)[0] * cv2.countNonZero(mask))


def _stripe_pixels(lit: np.ndarray, dark: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lit minus dark, and the mask of the pixels where it exceeds ``STRIPE_LEVEL``."""
    diff = cv2.subtract(lit, dark)
    _, mask = cv2.threshold(diff, STRIPE_LEVEL, 255, cv2.THRESH_BINARY)
    return diff, mask


def ambient_share(lit: np.ndarray, dark: np.ndarray) -> float:
    """The room's light under the stripes against the stripes' own: the dark frame's mean
    over the pixels the projectors lit by more than ``STRIPE_LEVEL``, over what they added
    there (0 with no stripe in view)."""
    diff, mask = _stripe_pixels(lit, dark)
    if not cv2.countNonZero(mask):
        return 0.0
    return float(cv2.mean(dark, mask)[0] / max(cv2.mean(diff, mask)[0], 1e-9))


class LitFrames:
    """A camera source whose frames carry what was lit, by evidence; uncertain ones dropped.

    Args:
        source: The camera.
        lighting: The projectors' timeline (the station switches the projectors through it).
        background: Alternate lit and dark frames and pair them (background subtraction).
        lit_state: The projectors lit in the lit frames (the enabled ones).
        max_drops: Frames dropped in a row before ``read`` gives up (``CameraError``).
    """

    def __init__(self, source: CameraSource, lighting: Lighting, *, background: bool = False,
                 lit_state: frozenset[str] = frozenset(), max_drops: int = 200):
        self.source = source
        self.lighting = lighting
        self._background = background
        self._relight = False
        self.background_why = ""  # why it is as it is, in auto mode
        self.lit_state = frozenset(lit_state)
        self.name = f"{source.name}+dark" if background else source.name
        self._max_drops = max_drops
        self.dropped = {"lighting uncertain": 0, "stale (lit before the switch)": 0, "brightness check": 0}
        self._signal: deque[float] = deque(maxlen=BRIGHTNESS_WINDOW)  # the stripe light of pairs kept
        self._refused = 0
        self._last: Frame | None = None  # the last frame returned for a lit state asked for

    @property
    def background(self) -> bool:
        """Whether lit and dark frames alternate (switched by ``app.darkframes.AutoDark`` in auto mode)."""
        return self._background

    @background.setter
    def background(self, on: bool) -> None:
        self._relight = self._background and not on
        self._background = on

    @property
    def trigger(self) -> str:
        return getattr(self.source, "trigger", "free")

    def read(self, timeout_s: float = 5.0) -> Frame:
        if self.lighting.held:  # a calibration capture switches the projectors itself
            return self._next(None, timeout_s)
        if not self.background:
            if self._relight:  # dark frames just stopped: the projectors lit again first
                self._relight = False
                return self._next(self.lit_state, timeout_s)
            return self._next(None, timeout_s)
        deadline = time.monotonic() + timeout_s
        while True:
            lit = self._next(self.lit_state, max(0.0, deadline - time.monotonic()))
            if lit.lit != self.lit_state:  # a capture took the projectors meanwhile: a frame as it is
                return lit
            dark = self._next(frozenset(), max(0.0, deadline - time.monotonic()))
            if dark.lit:
                return dark
            if self._bright_enough(lit, dark):
                return replace(lit, dark=dark.image, made_s=lit.made_s + dark.made_s)
            if time.monotonic() > deadline:
                raise CameraError(f"{self.name}: no lit/dark pair passed the brightness check in {timeout_s:.1f} s")

    @property
    def _warm(self) -> bool:
        """Whether the brightness check has its reference: until then each pair is taken
        ``REFERENCE_MARGIN_S`` clear of the switches (a latency set too short shows then)."""
        return len(self._signal) >= 3

    def _bright_enough(self, lit: Frame, dark: Frame) -> bool:
        """Whether the pair carries as much stripe light as the recent pairs kept. After
        ``REFERENCE_RETAKE`` refusals in a row (the scene changed) the reference is taken anew."""
        signal = stripe_light(lit.image, dark.image)
        recent = sorted(self._signal)
        if self._warm and signal < BRIGHTNESS_FLOOR * recent[len(recent) // 2]:
            self.dropped["brightness check"] += 2
            self._refused += 1
            if self._refused >= REFERENCE_RETAKE:
                self._signal.clear()
                self._refused = 0
            return False
        self._signal.append(signal)
        self._refused = 0
        return True

    def _next(self, want: frozenset[str] | None, timeout_s: float) -> Frame:
        """The next frame whose lighting is certain (and is ``want``, when given; the
        projectors are switched to it first). Until the brightness check has its reference,
        the frames seen between a switch and the one returned measure the latency. While a
        calibration capture holds the projectors, any frame whose lighting is certain: the
        capture chooses what is lit, and its frames must not wait on this one's."""
        switch = None
        if want is not None and self.lighting.state != want:
            switch = self.lighting.set(want, unless_held=True)
            want = None if switch is None else want
        margin = 0.0 if want is None or self._warm else REFERENCE_MARGIN_S
        measuring = switch is not None and margin > 0 and self._last is not None and self._last.lit != want
        if self.trigger == "software" and not measuring:
            # A software trigger exposes when asked: wait for the light instead of dropping.
            wait = self.lighting.settled + margin - time.monotonic()
            if 0 < wait < timeout_s:
                time.sleep(wait)
        seen: list[tuple[Frame, float]] = []  # frames since the switch, and their light (``_light``)
        deadline = time.monotonic() + timeout_s
        drops = 0
        while True:
            frame = self.source.read(max(0.0, deadline - time.monotonic()))
            if want is not None and self.lighting.held:
                want, measuring = None, False
            lit = self.lighting.lit(frame, margin)
            if lit is not None and (want is None or lit == want):
                frame = replace(frame, lit=lit)
                if measuring:
                    self._measure(switch, seen, self._light(frame, want))
                if want is not None:
                    self._last = frame
                return frame
            if measuring:
                seen.append((replace(frame, image=None, dark=None), self._light(frame, want)))
            self.dropped["lighting uncertain" if lit is None else "stale (lit before the switch)"] += 1
            drops += 1
            if drops >= self._max_drops or time.monotonic() > deadline:
                raise CameraError(f"{self.name}: {drops} frames in a row whose lighting was not certain "
                                  f"(is [projectors] latency_ms long enough, and the camera's queue?)")

    def _light(self, frame: Frame, want: frozenset[str]) -> float:
        """How much of the switch to ``want`` ``frame`` shows against the last frame returned
        (in the other state): the stripe light it gained, or lost."""
        before = self._last.image
        return stripe_light(frame.image, before) if want else stripe_light(before, frame.image)

    def _measure(self, switch: Switch, seen: list[tuple[Frame, float]], full: float) -> None:
        """What ``switch`` showed of the latency, from the frames ``seen`` since it against
        the ``full`` change of the frame returned well clear after it: the last frame that
        did not yet show the whole change, and the first after it."""
        if full <= 0 or not seen:
            return  # no stripe light in view, or no frame but the reference: nothing to tell
        first, last_old = seen[0][0], None
        for frame, light in seen:
            if light < (1 - SWITCHED_SHARE) * full:
                first, last_old = None, frame
            elif first is None:
                first = frame
        switched = self.lighting.shown(switch, first) if first is not None else None
        if switched is not None:
            late = self.lighting.shown(switch, last_old) if last_old is not None else None
            self.lighting.measured(late, max(0.0, switched))

    def making_s(self) -> float:
        """The camera's own time to make the next frame so far, and while the brightness
        check takes its reference, the two switches' margins a pair waits out by design."""
        warming = 2 * REFERENCE_MARGIN_S if self.background and not self._warm else 0.0
        return self.source.making_s() + warming

    def status(self) -> dict:
        return {**self.source.status(), "background_subtraction": self.background,
                "background_why": self.background_why,
                "dropped": dict(self.dropped), "dropped_total": sum(self.dropped.values()),
                "projector_latency": self.lighting.status()}

    def close(self) -> None:
        self.source.close()
