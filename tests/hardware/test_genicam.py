"""Industrial GenICam cameras through each library's own emulation: pypylon's emulated
camera (``PYLON_CAMEMU``) serving the project's rendered scenes from files through the real
pylon stack with a software trigger, and harvesters with the GenTL producer shipped in the
``genicam`` wheel (plumbing only: it has no trigger, exposure or gain). Each library is in
the test extra; a test skips only when its library cannot be imported here."""

import os
import time
from pathlib import Path

os.environ.setdefault("PYLON_CAMEMU", "1")  # before pylon's transport layers start

import cv2
import numpy as np
import pytest

from hardware.camera import CameraError
from hardware.genicam import GenTLCamera, PylonCamera, Settings
from vision.measure import Pipeline
from vision.render import render
from vision.rigs import misaligned_beam

pytestmark = pytest.mark.slow  # the vendors' native stacks: out of the quick loop
EMULATED = {"ImageFileMode": "On", "TestImageSelector": "Off"}


@pytest.fixture(scope="module")
def pylon():
    return pytest.importorskip("pypylon.pylon", reason="pypylon is not installed (pip install -e '.[pylon]')")


@pytest.fixture(scope="module")
def scenes(small_rig, tmp_path_factory):
    """Three rendered lit frames of two misaligned scenes, as the files the emulated camera
    serves (in name order), and the rig's calibration."""
    folder = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(28)
    images = []
    for i in range(3):
        beams = tuple(misaligned_beam(small_rig, lab, rng, max_tilt_deg=4, max_shift_mm=10) for lab in ("L", "K"))
        image = render(small_rig.scene(beams), rng)
        assert cv2.imwrite(str(folder / f"frame{i}.png"), image)
        images.append(image)
    return folder, images, small_rig.calibration


def settings(folder: Path, **kw) -> Settings:
    return Settings(**{"trigger": "software", "width": 640, "height": 512, **kw,
                       "features": {**EMULATED, "ImageFilename": str(folder), **kw.get("features", {})}})


@pytest.mark.parametrize("pixel_format", ["Mono8", "Mono12"])
def test_pylon_emulation_serves_the_rendered_frames_and_they_measure_as_the_files(pylon, scenes, pixel_format):
    folder, images, calibration = scenes
    cam = PylonCamera("", settings(folder, pixel_format=pixel_format, exposure_us=5000.0))
    try:
        frames = [cam.read(timeout_s=5.0) for _ in range(4)]
    finally:
        cam.close()
    assert cam.status()["bits"] == (8 if pixel_format == "Mono8" else 12)
    pipeline = Pipeline(calibration)
    for k, frame in enumerate(frames):
        # The files cycle in name order; Mono12 of an 8-bit file is its value x 16, and
        # the station's rounding to 8 bits gives the file back exactly.
        assert np.array_equal(frame.image, images[k % 3]), f"frame {k}"
        a, b = frame.exposed
        assert np.isfinite(a) and a < b  # from the software trigger to the frame's arrival
    assert [f.counter for f in frames] == list(range(frames[0].counter, frames[0].counter + 4))
    got = pipeline.measure(frames[1].image)
    want = pipeline.measure(images[1])
    for label in ("L", "K"):
        g, w = got.beam(label), want.beam(label)
        assert g.found and w.found, (g.reason, w.reason)
        assert np.array_equal(g.axis_points_mm, w.axis_points_mm)


def test_pylon_free_running_frames_carry_read_bounds_and_counters(pylon, scenes):
    folder, images, _ = scenes
    cam = PylonCamera("", settings(folder, trigger="free", features={"AcquisitionFrameRateEnable": "1",
                                                                     "AcquisitionFrameRate": "50"}))
    frames, returned = [], []
    try:
        for _ in range(6):
            frames.append(cam.read(timeout_s=5.0))
            returned.append(time.monotonic())
    finally:
        cam.close()
    counters = [f.counter for f in frames]
    assert counters == sorted(counters) and len(set(counters)) == 6
    for f, t in zip(frames, returned):
        assert any(np.array_equal(f.image, im) for im in images)
        # the exposure ended before the read returned, on the host's monotonic clock
        assert f.exposed[0] < f.exposed[1] <= t


@pytest.mark.parametrize("kw, key", [
    ({"exposure_us": 1e9}, "camera.exposure_us"),
    ({"gain_db": -5.0}, "camera.gain_db"),
    ({"pixel_format": "Mono77"}, "camera.pixel_format"),
    ({"width": 100000}, "camera.width"),
    ({"features": {"NoSuchFeature": "1"}}, "camera.features.NoSuchFeature"),
])
def test_pylon_refuses_what_the_camera_cannot_do_naming_the_config_key(pylon, scenes, kw, key):
    folder, _, _ = scenes
    with pytest.raises(CameraError) as err:
        PylonCamera("", settings(folder, **kw)).close()
    assert str(err.value).startswith(key + ":"), err.value
    # the camera was closed again: a corrected config opens it
    PylonCamera("", settings(folder)).close()


def test_pylon_names_an_absent_camera(pylon):
    with pytest.raises(CameraError, match=r"camera.source: no pylon camera 0000-9999"):
        PylonCamera("0000-9999", Settings())


@pytest.fixture(scope="module")
def producer():
    genicam = pytest.importorskip("genicam", reason="the genicam wheel is not installed (pip install -e '.[genicam]')")
    pytest.importorskip("harvesters.core", reason="harvesters is not installed (pip install -e '.[genicam]')")
    cti = sorted(Path(genicam.__file__).parent.rglob("*.cti"))
    if not cti:
        pytest.skip(f"the genicam wheel at {Path(genicam.__file__).parent} ships no simulated GenTL producer")
    return str(cti[0])


def test_harvesters_simulated_producer_delivers_mono8_frames_with_counters(producer):
    cam = GenTLCamera("", producer, Settings(trigger="free", pixel_format="Mono8"))
    try:
        frames = [cam.read(timeout_s=5.0) for _ in range(5)]
        status = cam.status()
    finally:
        cam.close()
    assert status["bits"] == 8 and status["connected"] and not cam.connected
    for f in frames:
        assert f.image.dtype == np.uint8 and f.image.ndim == 2 and f.image.shape[0] > 0
    counters = [f.counter for f in frames]
    assert all(b > a for a, b in zip(counters, counters[1:]))
    assert status["counter_gaps"] == counters[-1] - counters[0] - 4
    assert frames[-1].exposed[1] > frames[0].exposed[1]


@pytest.mark.parametrize("kw, key, feature", [
    ({"exposure_us": 1000.0}, "camera.exposure_us", "ExposureTime"),
    ({"gain_db": 1.0}, "camera.gain_db", "Gain"),
    ({"trigger": "software"}, "camera.trigger", "TriggerMode"),
])
def test_harvesters_refuses_a_feature_the_camera_lacks_naming_the_key_and_the_feature(producer, kw, key, feature):
    with pytest.raises(CameraError) as err:
        GenTLCamera("", producer, Settings(**{"trigger": "free", **kw})).close()
    assert str(err.value).startswith(f"{key}: genicam:// has no {feature} feature"), err.value
    GenTLCamera("", producer, Settings(trigger="free", pixel_format="Mono8")).close()  # released again


def test_harvesters_names_an_absent_camera_and_a_missing_producer(producer, tmp_path):
    with pytest.raises(CameraError, match=r"camera.source: no camera nope"):
        GenTLCamera("nope", producer, Settings(trigger="free"))
    with pytest.raises(CameraError, match=r"camera.producer: .*missing.cti.* is not a file"):
        GenTLCamera("", str(tmp_path / "missing.cti"), Settings(trigger="free"))


def test_pylon_hardware_trigger_is_armed_on_line1_and_gates_the_frames(pylon, scenes):
    folder, images, _ = scenes
    cam = PylonCamera("", settings(folder, trigger="hardware"))
    try:
        nodes = cam._cam.GetNodeMap()
        armed = {f: nodes.GetNode(f).ToString() for f in ("TriggerSelector", "TriggerMode", "TriggerSource",
                                                         "TriggerActivation")}
        assert armed == {"TriggerSelector": "FrameStart", "TriggerMode": "On", "TriggerSource": "Line1",
                         "TriggerActivation": "RisingEdge"}
        with pytest.raises(CameraError, match="no frame"):  # no pulse on the line: no frame
            cam.read(timeout_s=0.3)
        # Each frame's pulse: the controller's count when the camera was armed, plus the
        # frames since its first by the camera's own counter (a lost frame skips a pulse).
        cam.pulse_base = 100
        pulses = [cam._frame(images[0], counter, None).trigger for counter in (7, 8, 10)]
        assert pulses == [101, 102, 104] and cam.counter_gaps == 1
    finally:
        cam.close()
