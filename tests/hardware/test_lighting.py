"""Frames paired with the projectors by evidence: the lighting's rules on hand-made
timelines, and the free-running simulated camera (a queue of buffers, projectors that
switch late, partly lit exposures) judged from the pixels against noise-free renders
(``StripeTruth``), never from the station's own labels."""

import itertools
import time
from types import SimpleNamespace

import numpy as np
import pytest

from hardware.camera import Frame
from hardware.lighting import REFERENCE_RETAKE, Lighting, LitFrames
from hardware.link import ControllerLink
from hardware.sim import start_sim_station
from hardware.sim.camera import StripeTruth

NAMES = frozenset({"L1", "L2", "K1", "K2"})
# A frame exposed across a switch for even 3 % of its exposure (0.3 ms of 10) is caught:
# the share over thousands of stripe pixels has a noise far below that.
CLEAN = 0.03


def frame(exposed=None, trigger=None) -> Frame:
    return Frame(1, 0.0, frozenset(), np.zeros((2, 2), np.uint8), exposed=exposed, trigger=trigger)


class Counter:
    """A controller's PROJ answers: the trigger's count, advanced by hand."""

    def __init__(self):
        self.count = 0
        self.calls = []

    def __call__(self, name, on):
        self.calls.append((name, on))
        return {"exposures": self.count}


def test_a_frame_is_labelled_by_time_only_outside_the_switches_uncertain_windows():
    lighting = Lighting(lambda n, on: {}, NAMES, latency_s=0.02)
    assert lighting.lit(frame((0.0, 1.0))) is None  # nothing switched yet: unknown
    first = lighting.set(NAMES)
    time.sleep(0.03)  # past the first's latency
    second = lighting.set(frozenset({"L1"}))
    assert second.settled >= second.start + 0.02 and first.pulses is None
    between = (first.settled + 1e-6, second.start - 1e-6)
    assert lighting.lit(frame(between)) == NAMES
    assert lighting.lit(frame((second.settled, second.settled + 1.0))) == {"L1"}
    assert lighting.lit(frame((second.start - 1e-6, second.start + 1e-6))) is None  # across the command
    assert lighting.lit(frame((second.settled - 1e-3, second.settled + 1.0))) is None  # within the latency
    assert lighting.lit(frame((first.start - 1.0, first.start - 0.5))) is None  # before the first switch
    assert lighting.lit(frame((second.settled, second.settled + 1.0)), margin_s=0.5) is None
    assert lighting.lit(frame((second.settled + 0.5, second.settled + 1.0)), margin_s=0.5) == {"L1"}
    assert lighting.lit(frame(None)) is None and lighting.lit(frame((np.nan, 1.0))) is None


def test_a_frame_is_labelled_by_its_trigger_pulse_against_the_counts_answered():
    # Period 10 ms, latency 25 ms, exposure 5 ms; the switch answered at counts 100 and 101.
    # Pulse k exposes at k*10 ms: certainly before the switch if its exposure ended before
    # the first answer (k <= 99: the exposure of pulse 100 may straddle it); certainly
    # after once 25 ms have passed after the last (pulse 101's time <= the answer < pulse
    # 102's, so pulse 102 + 3 periods = 105 is the first certainly lit).
    counter = Counter()
    lighting = Lighting(counter, frozenset({"L1", "K1"}), latency_s=0.025, trigger_period_s=0.010)
    counter.count = 50
    lighting.set(frozenset({"L1", "K1"}))
    counter.count = 100
    original = lighting._switch
    answers = iter([100, 101])
    lighting._switch = lambda n, on: {"exposures": next(answers)}
    switch = lighting.set(frozenset())
    lighting._switch = original
    assert switch.pulses == (100, 101)
    labels = {k: lighting.lit(frame((0.0, 0.005), trigger=k)) for k in range(95, 110)}
    assert all(labels[k] == {"L1", "K1"} for k in range(95, 100))
    assert all(labels[k] is None for k in range(100, 105))
    assert all(labels[k] == frozenset() for k in range(105, 110))
    # A longer exposure (25 ms) reaches back: pulse 98's exposure may overlap the switch.
    assert lighting.lit(frame((0.0, 0.025), trigger=98)) is None
    assert lighting.lit(frame((0.0, 0.025), trigger=97)) == {"L1", "K1"}


def test_a_switch_that_fails_leaves_every_later_frame_uncertain():
    def fails(name, on):
        raise OSError("the controller is gone")

    lighting = Lighting(lambda n, on: {}, NAMES, latency_s=0.0)
    done = lighting.set(NAMES)
    lighting._switch = fails
    with pytest.raises(OSError):
        lighting.set(frozenset())
    assert lighting.lit(frame((done.settled, time.monotonic()))) is None
    assert lighting.state == frozenset() and lighting.settled == np.inf


@pytest.fixture
def free_running(request):
    """A simulated station with the free-running camera (``request.param``: its keyword
    arguments) and a link to its controller."""
    stations = []

    def start(**kw):
        station = start_sim_station(seed=kw.pop("seed", 3), rate_hz=kw.pop("rate_hz", 15.0), camera="free-running",
                                    **kw)
        # A second to answer: the controller shares a busy machine with the camera's renders.
        link = ControllerLink(station.port, reply_timeout_s=1.0)
        link.connect()
        stations.append((station, link))
        return station, link

    yield start
    for station, link in stations:
        link.close()
        station.close()


def shares(truth, f):
    """The lit frame's and the dark frame's share of the stripe light, from the pixels."""
    return truth.share(f.image, NAMES), truth.share(f.dark, NAMES)


def test_pairing_by_order_fails_on_a_free_running_camera(free_running):
    """Today's pairing before this change (switch, then the camera's next frame) on a
    camera with a queue, and projectors that take 100 ms to switch (a projector's frame
    buffers): the next frame was exposed before the switch (queued) or began within one
    period (67 ms) after it and ended before the light changed. The test can see it fail."""
    station, link = free_running(camera_queue=4, projector_latency_ms=100.0)
    truth = StripeTruth(station.scene())
    wrong = 0
    for _ in range(6):
        for n in sorted(NAMES):
            link.set_projector(n, True)
        lit = station.camera.read()
        for n in sorted(NAMES):
            link.set_projector(n, False)
        dark = station.camera.read()
        wrong += truth.share(lit.image, NAMES) < 1 - CLEAN or truth.share(dark.image, NAMES) > CLEAN
    assert wrong >= 5  # every pair, unless the machine stalled 100 ms between a switch and its read


@pytest.mark.slow
@pytest.mark.parametrize("kw, believed_ms", [
    (dict(camera_queue=4, projector_latency_ms=20.0), 30.0),
    (dict(camera_queue=1, projector_latency_ms=5.0, camera_exposure_ms=30.0, seed=5), 10.0),
    (dict(camera_queue=8, projector_latency_ms=60.0, rate_hz=30.0, seed=7), 70.0),
    (dict(camera_queue=4, projector_latency_ms=20.0, camera_timestamps=False, seed=11), 30.0),
], ids=["queue4-20ms", "queue1-long-exposure", "queue8-60ms-30Hz", "no-timestamps"])
def test_pairing_by_evidence_gives_clean_pairs(free_running, kw, believed_ms):
    station, link = free_running(**kw)
    source = LitFrames(station.camera, Lighting(link.set_projector, NAMES, latency_s=believed_ms / 1000.0),
                       background=True, lit_state=NAMES)
    truth = StripeTruth(station.scene())
    for _ in range(5):
        f = source.read(timeout_s=10.0)
        lit, dark = shares(truth, f)
        assert lit > 1 - CLEAN and abs(dark) < CLEAN, (lit, dark)
        assert f.lit == NAMES
    assert source.status()["dropped_total"] > 0  # frames exposed across the switches were dropped, not used


@pytest.mark.slow
def test_pairing_by_the_controllers_trigger_pulses(free_running):
    station, link = free_running(hardware_trigger=True, projector_latency_ms=20.0, rate_hz=20.0)
    assert station.camera.trigger == "hardware"
    lighting = Lighting(link.set_projector, NAMES, latency_s=0.03, trigger_period_s=0.05)
    lighting.set(NAMES)
    link.trigger(50)
    source = LitFrames(station.camera, lighting, background=True, lit_state=NAMES)
    truth = StripeTruth(station.scene())
    for _ in range(6):
        f = source.read(timeout_s=10.0)
        lit, dark = shares(truth, f)
        assert lit > 1 - CLEAN and abs(dark) < CLEAN, (lit, dark)
        assert f.trigger is not None
    link.trigger(0)


@pytest.mark.slow
def test_a_latency_believed_too_short_is_measured_from_the_first_pairs(free_running):
    """The station believes the projectors switch at once; they take 100 ms, longer than a
    frame period and an exposure: every frame the timeline would call certain after a
    switch carries the light from before it. The first pairs, taken well clear of the
    switches, measure the latency from the frames seen in between; every pair is clean,
    however loaded the machine."""
    station, link = free_running(projector_latency_ms=100.0, seed=13)
    lighting = Lighting(link.set_projector, NAMES, latency_s=0.0)
    source = LitFrames(station.camera, lighting, background=True, lit_state=NAMES)
    truth = StripeTruth(station.scene())
    for _ in range(6):
        lit, dark = shares(truth, source.read(timeout_s=30.0))
        assert lit > 1 - CLEAN and abs(dark) < CLEAN, (lit, dark)
    # Frames begun well after the confirmation still carried the old light: the configured 0
    # is proved too short, and the measured latency (at least the 100 ms less the answer's
    # way back) is taken in its place.
    assert lighting.late_s > 0.0 and lighting.measured_s > 0.05 and lighting.latency_s == lighting.measured_s
    assert source.status()["projector_latency"]["configured_ms"] == 0.0


class LaggingProjectors:
    """Projectors whose light follows each command ``lag_s`` later, and a camera exposing
    them when read (a binary stripe image), every 5 ms on a clock of its own: slow
    projectors made by hand, and a timeline the machine's load cannot shift."""

    name = "lagging"

    def __init__(self, lag_s: float):
        self.lag_s = lag_s
        self.now = 0.0
        self.events = [(-np.inf, False)]
        self.count = 0
        self.image = np.zeros((40, 40), np.uint8)
        self.image[:, 18:22] = 100

    def monotonic(self) -> float:
        return self.now

    def switch(self, name, on):
        self.events.append((self.now + self.lag_s, on))
        return {}

    def read(self, timeout_s=5.0):
        self.now += 0.005
        on = [on for at, on in self.events if at <= self.now][-1]
        self.count += 1
        image = self.image if on else np.zeros_like(self.image)
        return Frame(self.count, self.now, frozenset(), image, exposed=(self.now, self.now))

    def making_s(self):
        return 0.0


def test_projectors_slower_than_measured_are_caught_by_the_brightness_check(monkeypatch):
    """After the first pairs measured the projectors at 10 ms, they slow to 300 ms (a lamp
    warming, a projector's frame buffer), longer than the 8 pairs below (each about 30 ms):
    the timeline calls frames certain that carry the old light. Such pairs have no stripe
    light and are refused; after
    hardware.lighting.REFERENCE_RETAKE refusals in a row the reference is taken anew, clear of the
    switches, and measures the new latency. No pair kept is wrong."""
    projectors = LaggingProjectors(lag_s=0.01)
    monkeypatch.setattr("hardware.lighting.time", SimpleNamespace(monotonic=projectors.monotonic))
    lighting = Lighting(projectors.switch, frozenset({"L1"}), latency_s=0.0)
    source = LitFrames(projectors, lighting, background=True, lit_state=frozenset({"L1"}))
    for _ in range(3):
        source.read()
    assert 0.01 <= lighting.measured_s < 0.015  # the first frame after the switch, at most 5 ms late
    projectors.lag_s = 0.3
    for _ in range(6):
        f = source.read(timeout_s=30.0)
        assert f.image.max() == 100 and f.dark.max() == 0
    assert source.dropped["brightness check"] >= 2 * REFERENCE_RETAKE
    assert 0.3 <= lighting.measured_s < 0.305


def test_without_background_every_frame_kept_is_labelled_as_its_pixels_show(free_running):
    station, link = free_running()
    # Believed 100 ms (the projectors take 20): longer than a frame period, so that after
    # each switch some frame is certainly exposed within its uncertain window.
    lighting = Lighting(link.set_projector, NAMES, latency_s=0.1)
    source = LitFrames(station.camera, lighting)
    truth = StripeTruth(station.scene())
    seen = set()
    for state in itertools.islice(itertools.cycle([NAMES, frozenset({"L1", "K1"}), frozenset()]), 6):
        lighting.set(state)
        for _ in range(3):  # the queue's frames from before the switch, then the new light's
            f = source.read(timeout_s=5.0)
            assert f.dark is None
            seen.add(f.lit)
            if f.lit:
                assert truth.share(f.image, f.lit) > 1 - CLEAN
            if NAMES - f.lit:
                assert abs(truth.share(f.image, NAMES - f.lit)) < CLEAN
    assert len(seen) >= 2 and source.dropped["lighting uncertain"] > 0


def test_while_the_check_takes_its_reference_a_pair_is_in_the_making_for_its_margins():
    """The first pairs wait ``REFERENCE_MARGIN_S`` clear of each of their two switches by
    design: the frame watchdog is told (``making_s``), so that dark frames starting on a
    busy machine are no lost camera; once warm, only the camera's own time."""
    from hardware.lighting import REFERENCE_MARGIN_S

    class Source:
        name = "fake"

        def making_s(self):
            return 0.25

    frames = LitFrames(Source(), Lighting(lambda *_: None, NAMES, latency_s=0.0), background=True, lit_state=NAMES)
    assert frames.making_s() == 0.25 + 2 * REFERENCE_MARGIN_S
    frames._signal.extend([1.0, 1.0, 1.0])  # the reference taken
    assert frames.making_s() == 0.25
    frames.background = False
    assert frames.making_s() == 0.25


def test_a_capture_that_holds_the_projectors_never_waits_on_background_subtraction():
    """Dark frames on, the frame thread waiting for a lit frame: a calibration capture takes
    the projectors and switches them off. The thread does not switch them back while the
    capture holds them, and hands on the capture's dark frames at once instead of
    rejecting them until its timeout (a minute here: a stall, not a slow frame)."""
    import threading

    switched = []
    lighting = Lighting(lambda name, on: switched.append((threading.current_thread().name, name, on)), NAMES,
                        latency_s=0.0)

    class Source:
        name = "fake"

        def read(self, timeout_s):
            time.sleep(0.002)
            t = time.monotonic()
            return Frame(1, t, frozenset(), np.zeros((2, 2), np.uint8), exposed=(t, t + 1e-4))

        def making_s(self):
            return 0.0

    frames = LitFrames(Source(), lighting, background=True, lit_state=NAMES, max_drops=10 ** 6)
    frames._signal.extend([1.0, 1.0, 1.0])  # warm: no margins
    lighting.set(NAMES)
    got, stop = [], threading.Event()

    def frame_thread():  # the station's: lit and dark frames in turn, switched by it
        while not stop.is_set():
            got.append(frames.read(timeout_s=60.0))

    worker = threading.Thread(target=frame_thread, name="frames", daemon=True)
    worker.start()
    try:
        with lighting.hold("calibration"):
            held_from = len(switched)
            lighting.set(frozenset())  # the capture's dark view
            seen = len(got)
            deadline = time.monotonic() + 30
            while len(got) < seen + 3 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert len(got) >= seen + 3, "the frame thread stalled while the capture held the projectors"
            assert all(f.lit == frozenset() for f in got[seen:])
            assert all(who != "frames" for who, _, _ in switched[held_from:])
    finally:
        stop.set()
        worker.join(timeout=70)
