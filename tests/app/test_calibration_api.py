"""The calibration endpoints against a running simulated station: an arm's hand-eye, the
guided calibration of the camera and the light planes, and the check with a bar. A file of
their own (a station of their own): the longest tests, scheduled apart from the rest of the API's."""

import numpy as np
import pytest

from tests.app.conftest import A, O, V, served_station


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with served_station(tmp_path_factory.mktemp("data"), seed=8) as c:
        yield c


@pytest.mark.slow
def test_calibrate_an_arm_on_the_running_station(client):
    from hardware.sim import DEFAULT_T_CAM_BASE
    from vision.geometry import rotation_from_rotvec_deg

    assert client.post("/api/v1/calibration/arms/L", headers=O).status_code == 403
    assert client.post("/api/v1/calibration/arms/Z", headers=A).status_code == 404
    start = client.station.sim.arms.pose("L")
    r = client.post("/api/v1/calibration/arms/L", headers=A)
    assert r.status_code == 200, r.text
    body = r.json()
    truth = DEFAULT_T_CAM_BASE["L"]
    R = rotation_from_rotvec_deg(body["rotvec_deg"])
    err_deg = np.degrees(np.arccos(np.clip((np.trace(R.T @ truth.R) - 1) / 2, -1, 1)))
    # The moves made are read back from the controller, so the 2 % actuation error does not count.
    assert err_deg < 0.1 and np.linalg.norm(np.array(body["translation_mm"]) - truth.t) < 1.0
    assert body["moves"] == 6
    assert np.allclose(client.station.loop.T_cam_base["L"].t, body["translation_mm"])
    assert np.linalg.norm(client.station.sim.arms.pose("L").t - start.t) < 0.5  # put back
    assert client.get("/api/v1/status", headers=V).json()["state"] in ("measuring", "proposed", "aligned"), \
        client.station.loop.reason


@pytest.mark.slow
def test_guided_calibration_on_the_simulated_station(client, tmp_path):
    from vision.calibration.calibrate import plane_error

    assert client.post("/api/v1/calibration/capture", headers=O).status_code == 403
    assert client.post("/api/v1/calibration/capture?kind=plane&plane=Q9", headers=A).status_code == 422
    assert client.post("/api/v1/calibration/compute", headers=A).status_code == 422  # nothing captured
    # Fewer than the page asks for (the browser test follows the page's counts): enough to
    # check the result against the truth within the sigmas it claims.
    found = []
    for _ in range(10):
        r = client.post("/api/v1/calibration/capture?kind=camera", headers=A)
        assert r.status_code == 200, (r.text, client.station.loop.reason)
        found.append(r.json()["corners"])
    assert found.count(54) >= 7 and set(found) <= {0, 54}  # a board partly out of view is not used
    for plane in ("L1", "L2", "K1", "K2"):
        for _ in range(3):
            r = client.post(f"/api/v1/calibration/capture?kind=plane&plane={plane}", headers=A)
            assert r.json()["stripe_points"] > 50
    jpg = client.get(f"/api/v1/calibration/captures/{r.json()['id']}.jpg", headers=A)
    assert jpg.content[:2] == b"\xff\xd8"
    # The calibration is judged against the station's own tolerances, not the defaults.
    alignment = client.get("/api/v1/config", headers=V).json()["alignment"]
    tol = {"angle_deg": 0.1, "offset_mm": 0.25}
    r = client.put("/api/v1/config", headers=A, json={"alignment": {**alignment, "angle_tol_deg": tol["angle_deg"],
                                                                    "offset_tol_mm": tol["offset_mm"]}})
    assert r.status_code == 200, r.text
    result = client.post("/api/v1/calibration/compute", headers=A)
    assert result.status_code == 200, result.text
    cam = result.json()["camera"]
    assert abs(cam["fx"] / 900.0 - 1) < 0.005 and abs(cam["cx"] - 641.7) < 3
    path = client.post("/api/v1/calibration/save", headers=A).json()["path"]
    from vision.calibration import Calibration
    saved = Calibration.load(path)
    quality = saved.extra["quality"]
    for got, truth in zip(saved.planes, client.station.calibration.planes):
        # Within what the calibration says of itself (4 sigma).
        q = quality["planes"][got.name]
        angle, offset = plane_error(got, truth, np.array([truth.point[0], 0.0, 520.0]))
        assert angle < 4 * q["angle_sigma_deg"] and offset < 4 * q["offset_sigma_mm"], (got.name, angle, offset, q)
    # Three poses per plane do not measure the light sheet (four are needed), and the page is told.
    assert all(p.sheet_mm is None for p in saved.planes)
    assert all(p["sheet"].startswith("light sheet not measured") for p in result.json()["planes"])
    # The page gets the predicted misalignment sigma, the coverage map, and a warning when
    # three poses per plane are not enough for the tolerances.
    body = result.json()
    assert body["predicted"]["angle_deg"] > 0 and body["coverage"]["map"].count("\n") == 5
    pred = body["predicted"]
    judged = [w for w in body["warnings"] if "not good enough" in w]
    assert (pred["angle_deg"] > tol["angle_deg"] / 3 or pred["offset_mm"] > tol["offset_mm"] / 3) == bool(judged)
    assert all("tolerances (0.1 deg, 0.25 mm)" in w for w in judged)
    # The verdict the page leads with: good enough exactly when the calibration alone leaves
    # at most a third of each tolerance (both beams have two planes here); with the counts.
    assert body["good_enough"] == (pred["angle_deg"] <= tol["angle_deg"] / 3 and pred["offset_mm"] <= tol["offset_mm"] / 3)
    assert body["tolerance"] == tol and body["counts"]["camera_views"] == 10
    assert set(body["counts"]["plane_poses"]) == {p.name for p in client.station.calibration.planes}
    assert saved.predicted_sigma == {"angle_deg": pred["angle_deg"], "offset_mm": pred["offset_mm"]}
    live = client.get("/api/v1/calibration", headers=A).json()["coverage"]
    assert sum(map(sum, live["grid"])) >= 54 * 7 and 0 < live["cells_covered"] <= 1
    assert client.get("/api/v1/status", headers=V).json()["state"] in ("measuring", "proposed", "aligned"), \
        client.station.loop.reason
    assert client.station.sim.controller.projectors == {"L1": True, "L2": True, "K1": True, "K2": True}


@pytest.mark.slow
def test_calibration_check_with_a_bar_on_the_simulated_station(client):
    # The simulated person lays a straight bar across every plane for each bar capture; the
    # calibration in force (the simulation's true one) passes, straight and of its radius.
    r = client.post("/api/v1/calibration/check", headers=A)
    assert r.status_code == 422 and "no bar captured" in r.json()["detail"]
    for _ in range(3):
        r = client.post("/api/v1/calibration/capture?kind=bar", headers=A)
        assert r.status_code == 200 and r.json()["kind"] == "bar" and r.json()["stripe_points"] > 100, r.text
    assert client.post("/api/v1/calibration/check?radius_mm=nan", headers=A).status_code == 422
    r = client.post("/api/v1/calibration/check?radius_mm=25", headers=A)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["summary"]["healthy"] and body["summary"]["measured"] == 3, body
    for pose in body["poses"]:
        assert pose["angle_deg"] < 4 * pose["angle_sigma_deg"] and set(pose["radius_error_mm"]) == {"L", "K"}
    # The beams come back after the captures, and the projectors are as they were.
    assert client.station.sim.bar is None
    assert client.post("/api/v1/calibration/check", headers=O).status_code == 403
