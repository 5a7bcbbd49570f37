"""Camera sources: the simulated station's camera, OpenCV's real VideoCapture on a video
file the test writes, replay, recording, and lit/dark pairing through the controller
(the free-running camera's pairing: tests/hardware/test_lighting.py)."""

import json
import time

import cv2
import numpy as np
import pytest

from hardware.camera import CameraError, OpenCVCamera, Recorder, ReplaySource
from hardware.lighting import Lighting, LitFrames
from hardware.link import ControllerLink
from hardware.motion import MoveState
from hardware.sim import start_sim_station
from vision.geometry import angle_between_deg, distance_to_line
from vision.measure import Pipeline


@pytest.fixture(scope="module")
def sim():
    station = start_sim_station(seed=4, rate_hz=50.0)
    link = ControllerLink(station.port, reply_timeout_s=0.3)
    link.connect()
    yield station, link
    link.close()
    station.close()


def test_sim_camera_renders_the_arms_poses(sim):
    station, link = sim
    f1, f2 = station.camera.read(), station.camera.read()
    assert f2.id == f1.id + 1 and f2.timestamp >= f1.timestamp
    assert f1.lit == frozenset({"L1", "L2", "K1", "K2"})
    assert not np.array_equal(f1.image, f2.image)  # fresh noise every frame
    renders = station.camera.renders
    station.camera.read()
    assert station.camera.renders == renders  # still scene: no new render
    m = Pipeline(station.rig.calibration).measure(f1.image)
    for beam in station.arms.beams_cam():
        got = m.beam(beam.label)
        assert got.found, got.reason
        assert angle_between_deg(got.direction, beam.direction) < 0.1
        assert distance_to_line(got.axis_points_mm, beam.centre_mm, beam.direction).max() < 0.5


def test_a_move_shows_in_the_next_frames(sim):
    station, link = sim
    before = Pipeline(station.rig.calibration, radius_mm=25.0).measure(station.camera.read().image).beam("K")
    move = link.move("K", [0, 0, 0], [0.0, 0.0, 8.0])  # 8 mm along K's base z
    assert link.wait(move) == MoveState.DONE
    t0 = time.monotonic()
    frame = station.camera.read()
    assert time.monotonic() - t0 < 1.0
    after = Pipeline(station.rig.calibration, radius_mm=25.0).measure(frame.image).beam("K")
    shift = np.asarray(after.axis_points_mm) - np.asarray(before.axis_points_mm)
    expected = station.arms.T_cam_base["K"].R @ np.array([0, 0, 8.0])
    # The actuation error is a few per cent; the measurement sees it.
    assert np.allclose(shift.mean(axis=0), expected, atol=0.8)


def test_background_subtraction_switches_projectors_through_the_controller(sim):
    station, link = sim
    names = frozenset(station.controller.projectors)
    lighting = Lighting(link.set_projector, names, latency_s=0.03)
    source = LitFrames(station.camera, lighting, background=True, lit_state=names)
    frame = source.read()
    assert frame.lit == names and frame.dark is not None
    assert frame.image.astype(int).sum() > frame.dark.astype(int).sum()
    m = Pipeline(station.rig.calibration).measure(frame.image, frame.dark)
    assert all(c.found for c in m.beams)
    lighting.set(names)


def test_opencv_capture_of_a_video_file(tmp_path, station_frame):
    image, _ = station_frame
    small = cv2.resize(image, (320, 256))
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 256))
    assert writer.isOpened()
    for k in range(6):
        frame = small.copy()
        cv2.putText(frame, str(k), (10, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.2, 255, 3)
        writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    writer.release()
    cam = OpenCVCamera(str(path), width=320, height=256, queue=4)
    frames = []
    for _ in range(6):
        before = time.monotonic()
        frames.append(cam.read())
        # No timestamp on the monotonic clock from a file: the exposure is bounded by the
        # read times, the queue's worth of reads back.
        assert frames[-1].exposed[1] >= before
    assert [f.id for f in frames] == [1, 2, 3, 4, 5, 6]
    assert frames[0].image.shape == (256, 320) and frames[0].lit == frozenset()
    assert frames[4].exposed[0] == -np.inf and frames[5].exposed[0] > frames[0].exposed[1] - 1e-9
    # MJPG is lossy, but each frame is the one written.
    assert np.abs(frames[2].image.astype(int) - small.astype(int)).mean() < 6
    # At the end of the file the source reconnects (the file opens again) and says so.
    again = cam.read()
    assert cam.reconnects == 1 and again.id == 7
    cam.close()


def test_opencv_capture_reports_a_missing_device(tmp_path):
    cam = OpenCVCamera(str(tmp_path / "nothing.avi"))
    assert not cam.status()["connected"]
    with pytest.raises(CameraError, match="nothing.avi"):
        cam.read(timeout_s=0.3)


def test_recording_then_replaying_gives_the_same_measurements(sim, tmp_path):
    station, _ = sim
    pipeline = Pipeline(station.rig.calibration)
    rec = Recorder(tmp_path / "rec")
    originals = []
    for _ in range(3):
        frame = station.camera.read()
        m = pipeline.measure(frame.image).to_json()
        m.pop("elapsed_ms")
        rec.write(frame, m)
        originals.append((frame, m))
    rec.close()
    index = [json.loads(l) for l in (tmp_path / "rec" / "index.jsonl").read_text().splitlines()]
    assert [e["id"] for e in index] == [f.id for f, _ in originals]
    replay = ReplaySource(tmp_path / "rec", loop=False)
    for frame, m in originals:
        got = replay.read()
        assert got.id == frame.id and got.timestamp == frame.timestamp and got.lit == frame.lit
        again = pipeline.measure(got.image).to_json()
        again.pop("elapsed_ms")
        assert again == m
    with pytest.raises(CameraError, match="end of replay"):
        replay.read()


def test_replay_of_a_glob_pairs_dark_frames(tmp_path):
    img = np.full((8, 8), 100, np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    cv2.imwrite(str(tmp_path / "a.dark.png"), img // 2)
    cv2.imwrite(str(tmp_path / "b.png"), img)
    src = ReplaySource(str(tmp_path / "*.png"))
    a, b, a2 = src.read(), src.read(), src.read()
    assert a.dark is not None and a.dark[0, 0] == 50 and b.dark is None
    assert a2.id == 3  # looping
    with pytest.raises(CameraError, match="no images"):
        ReplaySource(tmp_path / "empty*.png")
