"""The station on a camera that behaves like a real one (free-running, a queue of four
buffers, projectors that switch 20 ms late): every lit/dark pair it measured and recorded
is judged from its pixels against noise-free renders, and its measurements against the
truth and against a clean pair rendered independently."""

import json

import cv2
import numpy as np
import pytest

from app.config import StationConfig
from app.station import Station
from hardware.sim.camera import StripeTruth
from tests.app.conftest import wait_until
from vision.geometry import angle_between_deg, distance_to_line
from vision.render import render

pytestmark = pytest.mark.slow
PAIRS = 8
CLEAN = 0.03  # as tests/hardware/test_lighting.py: 3 % of the stripe light is far above the noise


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A station measuring with background subtraction on the free-running camera, and the
    pairs it recorded."""
    root = tmp_path_factory.mktemp("station")
    config = StationConfig.model_validate({
        "sim": {"seed": 5, "camera": "free-running", "camera_queue": 4, "projector_latency_ms": 20.0},
        "projectors": {"latency_ms": 30.0},
        "camera": {"background_subtraction": True, "record": str(root / "rec")}})
    station = Station(config, root / "data").start()
    index = root / "rec" / "index.jsonl"
    try:
        wait_until(lambda: index.exists() and len(index.read_text().splitlines()) >= PAIRS, 60.0,
                   f"{PAIRS} recorded pairs")
        scene, truth = station.sim.scene(), station.sim.arms.beams_cam()
        status = station.camera.status()
        pipeline = station.frames.pipeline
    finally:
        station.stop()
    entries = [json.loads(line) for line in index.read_text().splitlines()]
    return root / "rec", entries, scene, truth, status, pipeline


def test_every_recorded_pair_is_lit_and_dark_by_its_pixels(recorded):
    folder, entries, scene, _, status, _ = recorded
    lit = frozenset(entries[0]["lit"])
    truth = StripeTruth(scene)
    assert lit == {"L1", "L2", "K1", "K2"}
    for e in entries:
        assert e["dark"] is not None and sorted(e["lit"]) == sorted(lit)
        image = cv2.imread(str(folder / e["image"]), cv2.IMREAD_UNCHANGED)
        dark = cv2.imread(str(folder / e["dark"]), cv2.IMREAD_UNCHANGED)
        assert truth.share(image, lit) > 1 - CLEAN, e["id"]
        assert abs(truth.share(dark, lit)) < CLEAN, e["id"]
    # The camera's queue and the projectors' latency made the station drop frames, and it says so.
    assert status["dropped_total"] > 0 and status["dropped"]["lighting uncertain"] > 0
    # The first pairs measured the projectors, 20 ms late (less the answer's way back), up to
    # a frame period (15 Hz) more: the configured 30 ms stands when longer.
    latency = status["projector_latency"]
    assert latency["configured_ms"] == 30.0 and 15.0 <= latency["measured_ms"] <= 20.0 + 1000 / 15
    assert latency["late_ms"] is None or latency["late_ms"] < 20.0
    assert latency["used_ms"] == max(30.0, latency["measured_ms"])


def test_the_pairs_measure_as_a_clean_pair_does_and_as_the_truth_is(recorded):
    _, entries, scene, truth, _, pipeline = recorded
    rng = np.random.default_rng(55)
    clean = pipeline.measure(render(scene, rng), render(scene, rng, frozenset()))
    for e in entries:
        m = {c["label"]: c for c in e["measurement"]["cylinders"]}
        for beam in truth:
            got, ref = m[beam.label], clean.beam(beam.label)
            assert got["found"] and ref.found, (got, ref.reason)
            d = np.asarray(got["direction"])
            # Accuracy's target: 0.1 deg and 0.5 mm from the truth.
            assert angle_between_deg(d, beam.direction) < 0.1
            assert distance_to_line(np.asarray(got["axis_points"]), beam.centre_mm, beam.direction).max() < 0.5
            # Against an independent clean pair: only the noise differs, within 4 sigma of both.
            sigma = np.hypot(got["direction_sigma_deg"], ref.direction_sigma_deg)
            assert angle_between_deg(d, ref.direction) < 4 * sigma, (beam.label, e["id"])


def test_auto_dark_frames_on_textured_beams_in_room_light(tmp_path):
    """Textured beams (albedo noise 0.3) in room light: refused on lit frames alone, each
    refusal naming a dark frame; the station takes dark frames by itself and measures them,
    the truth's axes within the targets. (Their stopping in a dark room: test_darkframes.py.)"""
    config = StationConfig.model_validate({"sim": {"seed": 3, "texture": 0.3, "room_light": 0.3},
                                           "loop": {"stable_frames": 4}})
    station = Station(config, tmp_path / "data").start()
    try:
        def found():
            m = station.frames.latest
            return m is not None and m.frame.dark is not None and all(b.found for b in m.measurement.beams) and m
        m = wait_until(found, 30.0, "both beams found on a lit/dark pair")
        assert station.camera.status()["background_subtraction"]
        assert "on since frame" in station.camera.status()["background_why"]
        beams = {b.label: b for b in m.measurement.beams}
        for truth in station.sim.arms.beams_cam():
            got = beams[truth.label]
            assert angle_between_deg(truth.direction, got.direction) < 0.1
            assert distance_to_line(got.axis_points_mm, truth.centre_mm, truth.direction).max() < 0.5
    finally:
        station.stop()
