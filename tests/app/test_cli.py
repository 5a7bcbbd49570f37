"""``trussalign measure``: the exact interface, run as a real process."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from vision.geometry import angle_between_deg


def _run(*args):
    return subprocess.run([sys.executable, "-m", "app.cli", *map(str, args)], capture_output=True, text=True)


@pytest.fixture(scope="module")
def files(tmp_path_factory, station, station_frame):
    d = tmp_path_factory.mktemp("cli")
    cal = d / "cal.json"
    station.calibration.save(cal)
    image, beams = station_frame
    img = d / "frame.png"
    cv2.imwrite(str(img), image)
    return d, cal, img, beams


def test_measure_prints_one_line_per_image_in_order(files):
    d, cal, img, beams = files
    out = _run("measure", "--calibration", cal, img, img)
    assert out.returncode == 0, out.stderr
    lines = [json.loads(l) for l in out.stdout.splitlines()]
    assert [l["image"] for l in lines] == [str(img), str(img)]
    first = lines[0]
    assert first["elapsed_ms"] > 0
    assert [c["label"] for c in first["cylinders"]] == ["L", "K"]
    for c, truth in zip(first["cylinders"], beams):
        assert c["found"] and c["method"] == "fit"
        assert set(c) == {"label", "found", "method", "direction", "axis_points", "radius_mm", "rms_mm",
                          "direction_sigma_deg", "position_sigma_mm", "axis_points_sigma_mm"}
        assert len(c["axis_points_sigma_mm"]) == 2 and min(c["axis_points_sigma_mm"]) > 0
        assert len(c["axis_points"]) == 2 and len(c["axis_points"][0]) == 3
        assert angle_between_deg(np.array(c["direction"]), truth.direction) < 0.1


def test_measure_corners_and_radius(files):
    d, cal, img, _ = files
    out = _run("measure", "--calibration", cal, "--method", "corners", img)
    assert out.returncode == 0
    assert json.loads(out.stdout)["cylinders"][0]["method"] == "corners"
    out = _run("measure", "--calibration", cal, "--radius", "25", img)
    assert json.loads(out.stdout)["cylinders"][0]["radius_mm"] == 25.0


def test_bad_images_get_an_error_line_and_the_others_go_on(files):
    d, cal, img, _ = files
    small = d / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10), np.uint8))
    junk = d / "junk.png"
    junk.write_bytes(b"not a png")
    out = _run("measure", "--calibration", cal, junk, img, small, d / "missing.png")
    assert out.returncode == 2
    lines = [json.loads(l) for l in out.stdout.splitlines()]
    assert len(lines) == 4
    assert "cannot read image" in lines[0]["error"] and lines[0]["image"] == str(junk)
    assert lines[1]["cylinders"][0]["found"]
    assert "10x10" in lines[2]["error"] and "1280x1024" in lines[2]["error"]
    assert "cannot read image" in lines[3]["error"]


def test_bad_calibration_and_arguments(files, tmp_path):
    d, cal, img, _ = files
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"camera": {}, "planes": []}))
    out = _run("measure", "--calibration", bad, img)
    assert out.returncode == 2 and "camera.width" in out.stderr and out.stdout == ""
    out = _run("measure", "--calibration", cal, "--radius", "-3", img)
    assert out.returncode == 2 and "--radius" in out.stderr
    out = _run("measure", "--calibration", cal, "--method", "magic", img)
    assert out.returncode == 2 and "magic" in out.stderr
    out = _run("measure", "--calibration", cal, "--dark", tmp_path / "nodark.png", img)
    assert out.returncode == 2 and "--dark" in out.stderr
    out = _run("measure", "--calibration", cal, "--region", "0", "0", "nan", "1", "1", "1", img)
    assert out.returncode == 2 and "--region: expected two corners" in out.stderr and out.stdout == ""


def test_dark_frame_path(files, station):
    from vision.render import render
    from vision.rigs import misaligned_beam
    d, cal, _, _ = files
    rng = np.random.default_rng(21)
    beams = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=5, max_shift_mm=15) for lab in ("L", "K"))
    scene = station.scene(beams, ambient=0.5)
    cv2.imwrite(str(d / "lit.png"), render(scene, rng))
    cv2.imwrite(str(d / "dark.png"), render(scene, rng, lit=frozenset()))
    out = _run("measure", "--calibration", cal, "--dark", d / "dark.png", "--radius", "25",
               "--region", "-900", "-500", "150", "900", "500", "1500", d / "lit.png")
    assert out.returncode == 0
    for c, truth in zip(json.loads(out.stdout)["cylinders"], beams):
        assert c["found"] and angle_between_deg(np.array(c["direction"]), truth.direction) < 0.1


@pytest.mark.slow
def test_bench_runs_a_small_set():
    out = _run("bench", "--set", "thesis", "--repeat", "1")
    assert out.returncode == 0, out.stderr
    assert "9/9" in out.stdout and "corners" in out.stdout


def test_bench_on_a_users_calibration(tmp_path, thesis):
    cal = tmp_path / "rig.json"
    thesis.calibration.save(cal)
    out = _run("bench", "--calibration", cal, "--poses", "2", "--repeat", "1")
    assert out.returncode == 0, out.stderr
    assert "2/2" in out.stdout
    bad = tmp_path / "bad.json"
    bad.write_text("[]")
    out = _run("bench", "--calibration", bad)
    assert out.returncode == 2 and "bad.json" in out.stderr


def test_plan_from_a_measure_line(files, tmp_path):
    d, cal, img, beams = files
    m = tmp_path / "m.json"
    m.write_text(_run("measure", "--calibration", cal, img).stdout)
    out = _run("plan", "--calibration", cal, "--measurement", m, "--mode", "reference")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["mode"] == "reference" and result["predicted"]["angle_deg"] < 1e-4
    assert all("move" in s and s["move"]["frame"] == f"base_{s['cylinder']}" for s in result["steps"])
    hold = json.loads(_run("plan", "--calibration", cal, "--measurement", m, "--hold", "L").stdout)
    assert {s["cylinder"] for s in hold["steps"]} == {"K"}


def test_plan_refuses_a_measurement_with_a_beam_not_found(files, tmp_path):
    d, cal, _, _ = files
    m = tmp_path / "m.json"
    m.write_text(json.dumps({"image": "x.png", "cylinders": [
        {"label": "L", "found": False, "reason": "stripe of plane L1 not found"},
        {"label": "K", "found": True, "direction": [1, 0, 0], "axis_points": [[0, 0, 500], [100, 0, 500]]}]}))
    out = _run("plan", "--calibration", cal, "--measurement", m)
    assert out.returncode == 2 and "beam L not found" in out.stderr and out.stdout == ""
    out = _run("plan", "--calibration", cal, "--measurement", m, "--target", "1,2")
    assert out.returncode == 2 and "--target" in out.stderr


@pytest.mark.slow
def test_calibrate_camera_then_planes(tmp_path, small_rig, checkerboard_views):
    from vision.calibration import Calibration
    from vision.calibration.calibrate import plane_error
    from vision.rigs import plane_calibration_views

    rig = small_rig
    rng = np.random.default_rng(9)
    views = []
    for name, img in checkerboard_views:
        cv2.imwrite(str(tmp_path / f"{name}.png"), img)
        views.append(tmp_path / f"{name}.png")
    out = _run("calibrate", "camera", "--board", "9x6", "--square", "30", *views, "-o", tmp_path / "camera.json")
    assert out.returncode == 0, out.stderr
    assert "reprojection RMS" in out.stderr
    cam = json.loads((tmp_path / "camera.json").read_text())["camera"]
    assert abs(cam["matrix"][0][0] / 450.0 - 1) < 0.005
    args = []
    for i in (0, 1):
        args.append("--plane")
        args.append(f"{rig.projectors[i].name}:L")
        for name, lit, dark in plane_calibration_views(rig, i, rng, 3):
            cv2.imwrite(str(tmp_path / f"{name}.png"), lit)
            cv2.imwrite(str(tmp_path / f"{name}.dark.png"), dark)
            args.append(tmp_path / f"{name}.png")
    out = _run("calibrate", "planes", "--camera", tmp_path / "camera.json", "--board", "9x6", "--square", "30",
               *args, "-o", tmp_path / "cal.json")
    assert out.returncode == 0, out.stderr
    cal = Calibration.load(tmp_path / "cal.json")
    assert [p.name for p in cal.planes] == ["L1", "L2"]
    quality = cal.extra["quality"]
    for got, truth in zip(cal.planes, rig.calibration.planes):
        # Within what the calibration says of itself (4 sigma; three poses of a 640x512 view
        # leave it a few tenths of a millimetre, mostly the depth scale of the camera's focal length).
        q = quality["planes"][got.name]
        angle, offset = plane_error(got, truth, np.array([truth.point[0], 0.0, 520.0]))
        assert 0 < q["angle_sigma_deg"] and angle < 4 * q["angle_sigma_deg"], (angle, q)
        assert 0 < q["offset_sigma_mm"] and offset < 4 * q["offset_sigma_mm"], (offset, q)
        # Three poses do not measure the light sheet (a line's scatter needs four), and it says so.
        assert got.sheet_mm is None and q["sheet_mm"] is None
    assert out.stderr.count("light sheet not measured (4 or more poses with dark views needed)") == 2
    assert quality["predicted"] is None  # one beam: no misalignment to predict
    assert "coverage of the image" in out.stderr and quality["coverage"]["cells_covered"] > 0
    # Refusals: a bad board, too few views (a view without its dark one is taken lit-only, and said so).
    assert "COLSxROWS" in _run("calibrate", "camera", "--board", "9by6", "--square", "30", views[0], "-o",
                               tmp_path / "x.json").stderr
    (tmp_path / "lonely.png").write_bytes((tmp_path / "view00.png").read_bytes())
    out = _run("calibrate", "planes", "--camera", tmp_path / "camera.json", "--board", "9x6", "--square", "30",
               "--plane", "L1:L", tmp_path / "lonely.png", "-o", tmp_path / "y.json")
    assert out.returncode == 2 and "no lonely.dark.png beside it" in out.stderr
    assert "3 or more target poses are needed" in out.stderr and not (tmp_path / "y.json").exists()
    # The station config whose tolerances judge the calibration: a missing one is named at once.
    out = _run("calibrate", "planes", "--camera", tmp_path / "camera.json", "--board", "9x6", "--square", "30",
               "--config", tmp_path / "nowhere.toml", *args, "-o", tmp_path / "y.json")
    assert out.returncode == 2 and "nowhere.toml" in out.stderr and not (tmp_path / "y.json").exists(), out.stderr
    out = _run("calibrate", "camera", "--board", "9x6", "--square", "30", *views[:2], "-o", tmp_path / "z.json")
    assert out.returncode == 2 and "4 or more are needed" in out.stderr
    # ChArUco: a malformed option, an unknown dictionary, a marker as large as the square.
    out = _run("calibrate", "camera", "--board", "9x6", "--square", "30", "--charuco", "DICT_4X4_50", *views,
               "-o", tmp_path / "c.json")
    assert out.returncode == 2 and "DICTIONARY:MARKER_MM" in out.stderr
    for spec, expected in (("DICT_NOPE:20", "'DICT_NOPE' is not one of OpenCV's"), ("DICT_4X4_50:30", "less than")):
        out = _run("calibrate", "camera", "--board", "9x6", "--square", "30", "--charuco", spec, *views,
                   "-o", tmp_path / "c.json")
        assert out.returncode == 2 and expected in out.stderr, out.stderr
    assert not (tmp_path / "c.json").exists()


@pytest.mark.slow
def test_calibrate_camera_from_charuco_views(tmp_path, charuco_views):
    # Views of a ChArUco board, every third one partly out of the image, through the CLI.
    views = []
    for name, img in charuco_views:
        views.append(tmp_path / f"{name}.png")
        cv2.imwrite(str(views[-1]), img)
    args = ("calibrate", "camera", "--board", "9x6", "--square", "30", "--charuco", "DICT_4X4_50:18", *views,
            "-o", tmp_path / "camera.json")
    out = _run(*args)
    assert out.returncode == 0, out.stderr
    assert "standard deviations: fx" in out.stderr
    # A view left out by hand is not used (nor listed with its error).
    out = _run(*args, "--drop", str(views[0]))
    assert out.returncode == 0 and f"{views[0]}:" not in out.stderr, out.stderr
    assert json.loads((tmp_path / "camera.json").read_text())["quality"]["views_used"] <= len(views) - 1
    K = np.array(json.loads((tmp_path / "camera.json").read_text())["camera"]["matrix"])
    assert abs(K[0, 0] / 450.0 - 1) < 0.002 and abs(K[1, 1] / 450.0 - 1) < 0.002
    assert abs(K[0, 2] - 320.6) < 1 and abs(K[1, 2] - 255.2) < 1


@pytest.mark.slow
def test_calibrate_on_a_circle_grid_then_verify_with_a_bar(tmp_path, small_rig):
    # The whole procedure on an asymmetric circle grid (OpenCV's 4x11, 20 mm rows), with one
    # plane's views lit-only; then the gauge check with the true calibration and with a
    # plane moved by a millimetre.
    from vision.calibration import Calibration
    from vision.calibration.calibrate import plane_error
    from vision.rigs import bar_frames, camera_calibration_views, plane_calibration_views

    rig = small_rig
    rng = np.random.default_rng(21)
    board = dict(cols=4, rows=11, square_mm=20.0, circles="asymmetric", circle_radius_mm=5.0)
    grid = ("--board", "4x11", "--square", "20", "--circles", "asymmetric")
    views = []
    for name, img in camera_calibration_views(rig, rng, 10, min_tilt_deg=25, max_tilt_deg=55, **board):
        views.append(tmp_path / f"{name}.png")
        cv2.imwrite(str(views[-1]), img)
    out = _run("calibrate", "camera", *grid, *views, "-o", tmp_path / "camera.json")
    assert out.returncode == 0, out.stderr
    assert "coverage of the image" in out.stderr and "way to the image corners" in out.stderr
    camera = json.loads((tmp_path / "camera.json").read_text())
    assert abs(camera["quality"]["circle_radius_mm"] - 5.0) < 0.15  # read from the views
    args = []
    for i in (1, 2):  # the inner planes, whose boards the 640x512 view holds whole
        p = rig.calibration.planes[i]
        args += ["--plane", f"{p.name}:{p.beam}"]
        for name, lit, dark in plane_calibration_views(rig, i, rng, 3, **board):
            cv2.imwrite(str(tmp_path / f"{name}.png"), lit)
            if i == 2:  # K1's views with their dark views; L2's lit-only
                cv2.imwrite(str(tmp_path / f"{name}.dark.png"), dark)
            args.append(tmp_path / f"{name}.png")
    out = _run("calibrate", "planes", "--camera", tmp_path / "camera.json", *grid, *args, "-o", tmp_path / "cal.json")
    assert out.returncode == 0, out.stderr
    assert "L2-0.png: no L2-0.dark.png beside it" in out.stderr and "K1-0.dark" not in out.stderr
    assert "has one light plane: the station cannot measure it" in out.stderr
    cal = Calibration.load(tmp_path / "cal.json")
    for got, truth in zip(cal.planes, rig.calibration.planes[1:3]):
        q = cal.extra["quality"]["planes"][got.name]
        angle, offset = plane_error(got, truth, np.array([truth.point[0], 0.0, 520.0]))
        assert angle < 4 * q["angle_sigma_deg"] and offset < 4 * q["offset_sigma_mm"], (got.name, angle, offset, q)
    # The gauge: a straight bar across all four planes, three poses.
    for k, (_, image) in enumerate(bar_frames(rig, 3, np.random.default_rng(5))):
        cv2.imwrite(str(tmp_path / f"bar{k}.png"), image)
    bars = [tmp_path / f"bar{k}.png" for k in range(3)]
    rig.calibration.save(tmp_path / "true.json")
    out = _run("calibrate", "verify", "--calibration", tmp_path / "true.json", "--radius", "25", *bars)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["healthy"] and summary["measured"] == 3
    moved = rig.calibration.to_dict()
    moved["planes"][3]["point"] = (np.array(moved["planes"][3]["point"]) + np.array(moved["planes"][3]["normal"])).tolist()
    (tmp_path / "moved.json").write_text(json.dumps(moved))
    out = _run("calibrate", "verify", "--calibration", tmp_path / "moved.json", "--radius", "25", *bars)
    assert out.returncode == 1 and "calibration check FAILED" in out.stderr and "FAILED: angle" in out.stderr
    assert not json.loads(out.stdout)["healthy"]
    # Refusal: a target given twice over (a calibration of one beam: tests/vision/test_verify.py).
    out = _run("calibrate", "camera", *grid, "--charuco", "DICT_4X4_50:10", *views, "-o", tmp_path / "x.json")
    assert out.returncode == 2 and "--circles and --charuco: give one target" in out.stderr
