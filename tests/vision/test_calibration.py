import json
import re
import math

import cv2
import numpy as np
import pytest

from vision.calibration import Calibration, CalibrationError, Camera, LightPlane


def _doc():
    return {
        "units": "mm",
        "camera": {"width": 640, "height": 480, "matrix": [[800, 0, 320], [0, 810, 240], [0, 0, 1]],
                   "distortion": [-0.1, 0.02, 0.001, -0.001, 0.0]},
        "planes": [
            {"name": "A1", "cylinder": "A", "normal": [2, 0, 0], "point": [-100, 0, 600]},
            {"name": "A2", "cylinder": "A", "normal": [1, 0, 0], "point": [-250, 5, 600]},
        ],
        "operator_notes": {"kept": True},
    }


def test_round_trip_keeps_extra_keys_and_normalises(tmp_path):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(_doc()))
    cal = Calibration.load(path)
    assert cal.beams == ["A"]
    assert np.allclose(cal.planes[0].normal, [1, 0, 0])
    assert cal.planes[0].offset_mm == pytest.approx(-100)
    out = tmp_path / "out.json"
    cal.save(out)
    again = json.loads(out.read_text())
    assert again["operator_notes"] == {"kept": True}
    assert Calibration.load(out).planes[1].point.tolist() == [-250, 5, 600]
    # The light sheet's thickness, where calibration measured it, is kept with its sigma.
    doc = _doc()
    doc["planes"][0].update(sheet_mm=1.2, sheet_sigma_mm=0.05)
    cal = Calibration.from_dict(doc)
    assert (cal.planes[0].sheet_mm, cal.planes[0].sheet_sigma_mm, cal.planes[1].sheet_mm) == (1.2, 0.05, None)
    assert cal.planes[0].sheet_lower_mm == pytest.approx(1.1)
    back = cal.to_dict()["planes"]
    assert back[0]["sheet_mm"] == 1.2 and "sheet_mm" not in back[1]


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("camera"), "camera"),
    (lambda d: d["camera"].update(width=0), "camera.width"),
    (lambda d: d["camera"].update(matrix=[[1, 0], [0, 1]]), "camera.matrix"),
    (lambda d: d["camera"].update(distortion=[0, 0, 0, 0]), "camera.distortion"),
    (lambda d: d["planes"][1].update(normal=[0, 0, 0]), "planes[1].normal"),
    (lambda d: d["planes"][0].update(point="here"), "planes[0].point"),
    (lambda d: d["planes"][0].pop("cylinder"), "planes[0].beam"),
    (lambda d: d.update(quality={"predicted": {"angle_deg": float("nan"), "offset_mm": 0.1}}),
     "quality.predicted.angle_deg"),
    (lambda d: d.update(quality={"predicted": {"angle_deg": 0.01, "offset_mm": -1}}), "quality.predicted.offset_mm"),
    (lambda d: d.update(units="inch"), "units"),
    (lambda d: d["planes"][1].update(name="A1"), "planes"),
    (lambda d: d["planes"][0].update(sheet_mm=-0.5), "planes[0].sheet_mm"),
    (lambda d: d["planes"][0].update(sheet_mm=float("nan")), "planes[0].sheet_mm"),
    (lambda d: d["planes"][1].update(sheet_mm="thin"), "planes[1].sheet_mm"),
    (lambda d: d["planes"][1].update(sheet_sigma_mm=0.1), "planes[1].sheet_sigma_mm"),
])
def test_bad_fields_are_named(mutate, field):
    doc = _doc()
    mutate(doc)
    with pytest.raises(CalibrationError, match=re.escape(f"x.json: field '{field}'")):
        Calibration.from_dict(doc, source="x.json")


def test_unreadable_files_are_named(tmp_path):
    with pytest.raises(CalibrationError, match="missing.json: cannot read"):
        Calibration.load(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match="bad.json: not valid JSON"):
        Calibration.load(bad)


def test_triangulation_hand_computed():
    # Plane z = 500: the ray (0.1, -0.2, 1) meets it at (50, -100, 500).
    flat = LightPlane("P", "A", np.array([0.0, 0.0, 1.0]), np.array([7.0, 3.0, 500.0]))
    assert np.allclose(flat.triangulate(np.array([[0.1, -0.2]])), [[50, -100, 500]])
    # Plane x + z = 400 (normal (1,0,1)/sqrt2): the ray (0.2, 0, 1) meets it at t = 400/1.2.
    tilted = LightPlane("Q", "A", np.array([1.0, 0.0, 1.0]) / math.sqrt(2), np.array([0.0, 0.0, 400.0]))
    t = 400 / 1.2
    assert np.allclose(tilted.triangulate(np.array([[0.2, 0.0]])), [[0.2 * t, 0, t]])
    assert tilted.collineation.shape == (4, 3)
    # A ray meeting the plane behind the camera has no point.
    behind = LightPlane("R", "A", np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -100.0]))
    assert np.isnan(behind.triangulate(np.array([[0.1, 0.1]]))).all()


def test_undistort_inverts_opencv_projection():
    cam = Camera(1280, 1024, np.array([[700.0, 0, 641.7], [0, 705.0, 509.8], [0, 0, 1]]),
                 np.array([-0.12, 0.03, 0.0004, -0.0003, 0.001]))
    rng = np.random.default_rng(0)
    xy = rng.uniform([-0.85, -0.7], [0.85, 0.7], size=(500, 2))
    p = np.ascontiguousarray(np.column_stack([xy, np.ones(len(xy))]))
    px, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.matrix, cam.distortion)
    px = px.reshape(-1, 2)
    assert np.allclose(cam.distort(xy), px, atol=1e-9)
    assert np.abs(cam.undistort(px) - xy).max() < 1e-10


def test_first_order_shifts_match_the_lens():
    """``image_shift`` and ``undistort_shift`` against distorting and undistorting anew."""
    cam = Camera(1280, 1024, np.array([[700.0, 0, 641.7], [0, 705.0, 509.8], [0, 0, 1]]),
                 np.array([-0.12, 0.03, 0.0004, -0.0003, 0.001]))
    rng = np.random.default_rng(1)
    xy = rng.uniform([-0.8, -0.65], [0.8, 0.65], size=(300, 2))
    shift_px = rng.uniform(-0.5, 0.5, size=(300, 2))
    exact = cam.undistort(cam.distort(xy) + shift_px)
    # Second-order terms of a half-pixel shift: far below a thousandth of a pixel.
    assert np.abs(cam.distort(cam.undistort_shift(xy, shift_px)) - cam.distort(exact)).max() < 1e-4
    shift_norm = exact - xy
    assert np.abs(cam.image_shift(xy, shift_norm) - shift_px).max() < 1e-4


def test_a_beam_with_one_plane_loads_and_is_reported_unmeasurable(station, station_frame):
    # calibrate planes may write a file where a beam has one plane (with a warning); the
    # station loads it and says, for that beam, why it cannot be measured.
    from vision.measure import Pipeline

    doc = station.calibration.to_dict()
    doc["planes"] = [p for p in doc["planes"] if p["name"] != "K2"]
    cal = Calibration.from_dict(doc, source="x.json")
    image, _ = station_frame
    m = Pipeline(cal, radius_mm=25.0).measure(image)
    k = m.beam("K")
    assert not k.found and "1 light plane" in k.reason and "two or more" in k.reason
    assert m.beam("L").found
