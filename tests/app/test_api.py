"""Every REST endpoint and its errors, against a running simulated station."""

import json
import time

import cv2
import numpy as np
import pytest

from app.api import routes
from app.api.guard import RateLimit
from app.loop import RELEASE_HOLDOFF_S
from tests.app.conftest import A, O, V, served_station, wait_until

@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with served_station(tmp_path_factory.mktemp("data"), seed=8) as c:
        yield c


def _proposal(client):
    r = wait_until(lambda: (lambda r: r if r.status_code == 200 else None)(client.get("/api/v1/proposal", headers=V)))
    return r.json()


def test_tokens_and_roles(client):
    assert client.get("/api/v1/status").status_code == 401
    assert client.get("/api/v1/status", headers={"Authorization": "Bearer nope"}).status_code == 401
    assert client.get("/api/v1/status?token=v").status_code == 200
    r = client.post("/api/v1/proposal/x/approve", headers=V)
    assert r.status_code == 403 and "operator" in r.json()["detail"]
    assert client.put("/api/v1/config", headers=O, json={}).status_code == 403
    for path in ("/api/v1/measurement", "/api/v1/proposal", "/api/v1/history", "/api/v1/config",
                 "/api/v1/frame.jpg", "/api/v1/scene.glb", "/api/v1/moves/x", "/api/v1/viser"):
        assert client.get(path).status_code == 401, path


def test_status_and_measurement(client):
    wait_until(lambda: client.station.latest)
    s = client.get("/api/v1/status", headers=V).json()
    assert s["camera"]["connected"] and s["serial"]["connected"] and not s["estop"]
    assert s["frame_id"] >= 1 and s["method"] == "fit" and s["alignment_mode"] == "hold"
    m = client.get("/api/v1/measurement", headers=V).json()
    assert set(m) >= {"frame_id", "timestamp", "cylinders", "misalignment"}
    assert [c["label"] for c in m["cylinders"]] == ["L", "K"] and all(c["found"] for c in m["cylinders"])
    assert m["misalignment"]["angle_deg"] > 0.5  # the simulated station starts visibly misaligned


def test_approve_once_then_move_finishes(client):
    p = _proposal(client)
    assert p["mode"] == "hold" and p["steps"] and "predicted" in p and p["frame_id"] >= 1
    r = client.post(f"/api/v1/proposal/{p['id']}/approve", headers=O)
    assert r.status_code == 202, r.text
    move_id = r.json()["move_id"]
    again = client.post(f"/api/v1/proposal/{p['id']}/approve", headers=O)
    assert again.status_code == 409, again.text
    now = client.get("/api/v1/proposal", headers=V)
    assert now.status_code == 204 or now.json()["id"] != p["id"]  # the approved proposal is no longer open
    done = wait_until(lambda: (lambda m: m if m["state"] in ("done", "failed") else None)(
        client.get(f"/api/v1/moves/{move_id}", headers=V).json()), 30)
    assert done["state"] == "done" and done["steps_done"] == len(p["steps"]), done
    assert client.get("/api/v1/moves/nosuch", headers=V).status_code == 404
    assert client.post("/api/v1/proposal/nosuch/approve", headers=O).status_code == 404
    h = client.get("/api/v1/history", headers=V).json()
    assert any(e["kind"] == "approval" and e["who"] == "operator" for e in h["audit"])


def _move_size(p):
    """A proposal's whole rotation (deg) and translation (mm), summed over its steps."""
    deg = sum(abs(s["angle_deg"]) for s in p["steps"] if s["kind"] == "rotate")
    mm = float(np.linalg.norm(np.sum([s["vector_mm"] for s in p["steps"] if s["kind"] == "translate"], axis=0)))
    return deg, mm


def test_reject_and_stale(client):
    p = _proposal(client)
    assert client.post(f"/api/v1/proposal/{p['id']}/reject", headers=O).json() == {"rejected": p["id"]}
    assert client.post(f"/api/v1/proposal/{p['id']}/approve", headers=O).status_code == 409
    assert client.post(f"/api/v1/proposal/{p['id']}/reject", headers=O).status_code == 409
    # A reason, and a smaller step: the next proposal goes half the way (nothing moved, so
    # half of the whole move the first one made), and says what it leaves.
    whole = _proposal(client)
    for bad in ({"fraction": 0}, {"fraction": 1.5}, {"fraction": "half"}, {"reason": "x" * 501}, {"why": "no"}):
        r = client.post(f"/api/v1/proposal/{whole['id']}/reject", headers=O, json=bad)
        assert r.status_code == 422 and next(iter(bad)) in r.text, (bad, r.text)
    r = client.post(f"/api/v1/proposal/{whole['id']}/reject", headers=O,
                    json={"reason": "too far at once", "fraction": 0.5})
    assert r.status_code == 200, r.text
    half = _proposal(client)
    assert whole["fraction"] == 1 and half["fraction"] == 0.5
    (deg, mm), (half_deg, half_mm) = _move_size(whole), _move_size(half)
    assert abs(half_deg - deg / 2) < 0.05 * deg + 0.02 and abs(half_mm - mm / 2) < 0.05 * mm + 0.1, (deg, mm, half_deg, half_mm)
    assert half["predicted"]["offset_mm"] > 0.3 * whole["measured"]["offset_mm"]  # half the way is left
    audit = client.get("/api/v1/history", headers=V).json()["audit"]
    rejection = next(e for e in audit if e["kind"] == "rejection" and e["proposal_id"] == whole["id"])
    assert rejection["detail"] == {"reason": "too far at once", "fraction": 0.5}


def test_estop_from_any_token_release_needs_operator(client):
    r = client.post("/api/v1/estop", headers=V)
    assert r.status_code == 200 and r.json()["state"] == "estopped"
    assert client.get("/api/v1/status", headers=V).json()["estop"]
    assert client.get("/api/v1/proposal", headers=V).status_code == 204
    assert client.put("/api/v1/mode", headers=O, json={"auto": True}).status_code == 423
    time.sleep(RELEASE_HOLDOFF_S)  # no release this soon after the e-stop
    assert client.post("/api/v1/estop/release", headers=V).status_code == 403
    assert client.post("/api/v1/estop/release", headers=O).json()["state"] == "measuring"
    assert client.post("/api/v1/estop/release", headers=O).status_code == 409
    p = _proposal(client)
    assert client.post(f"/api/v1/proposal/{p['id']}/reject", headers=O).status_code == 200


def test_estop_blocks_approval_with_423(client):
    p = _proposal(client)
    client.post("/api/v1/estop", headers=O)
    assert client.post(f"/api/v1/proposal/{p['id']}/approve", headers=O).status_code == 423
    time.sleep(RELEASE_HOLDOFF_S)
    client.post("/api/v1/estop/release", headers=O)


def test_mode_and_config(client):
    r = client.put("/api/v1/mode", headers=O, json={"alignment_mode": "reference", "method": "corners"})
    assert r.json()["alignment_mode"] == "reference" and r.json()["method"] == "corners"
    assert client.put("/api/v1/mode", headers=O, json={"hold": "Z"}).status_code == 422
    assert client.put("/api/v1/mode", headers=O, json={"alignment_mode": "sideways"}).status_code == 422
    assert client.put("/api/v1/mode", headers=O, json={"auto": "maybe"}).status_code == 422
    client.put("/api/v1/mode", headers=O, json={"alignment_mode": "hold", "method": "fit"})
    cfg = client.get("/api/v1/config", headers=V).json()
    assert cfg["limits"]["max_step_deg"] == 5.0 and "auth" not in cfg
    # The camera's source (a stream URL may carry credentials) is the admin's to read.
    assert client.station.config.camera.source not in (cfg["camera"]["source"], "")
    for headers in (V, O):
        assert "admin" in client.get("/api/v1/config", headers=headers).json()["camera"]["source"]
    assert client.get("/api/v1/config", headers=A).json()["camera"]["source"] == client.station.config.camera.source
    r = client.put("/api/v1/config", headers=A, json={"limits": {**cfg["limits"], "max_step_deg": 3.0}})
    assert r.status_code == 200 and r.json()["applied"] == ["limits"]
    assert client.station.loop.settings.limits.max_step_deg == 3.0
    bad = client.put("/api/v1/config", headers=A, json={"limits": {"max_step_deg": -1}})
    assert bad.status_code == 422 and "limits.max_step_deg" in bad.json()["detail"]
    assert client.put("/api/v1/config", headers=A, json={"nonsense": {}}).status_code == 422
    # Leave the station as the next test expects it.
    assert client.put("/api/v1/config", headers=A, json={"limits": cfg["limits"]}).status_code == 200
    assert client.station.loop.settings.limits.max_step_deg == 5.0


def test_frame_jpeg_and_scene_glb(client):
    hub, frames = client.app.state.hub, client.station.frames
    wait_until(lambda: frames.latest)
    assert hub.watchers == 0
    first, drawn = frames.latest.frame_id, hub._version
    wait_until(lambda: frames.latest.frame_id > first + 2, what="three more frames")
    assert hub._version == drawn  # nobody streams: nothing drawn...
    r = client.get("/api/v1/frame.jpg", headers=V)
    assert hub._version == drawn + 1 and int(r.headers["x-frame-id"]) > first + 2  # ...until asked, the newest
    assert r.headers["content-type"] == "image/jpeg" and r.content[:2] == b"\xff\xd8"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (1024, 1280, 3)
    glb = client.get("/api/v1/scene.glb", headers=V)
    assert glb.content[:4] == b"glTF"
    assert b"beams_L" in glb.content and b"planes_K2" in glb.content


def test_downloads_history_audit_and_the_raw_frame(client):
    """The CSV files read back as the JSON history says; the PNG is the captured frame itself."""
    import csv
    import io

    wait_until(lambda: client.station.frames.latest)
    png = client.get("/api/v1/frame.png", headers=V)
    assert png.headers["content-type"] == "image/png" and "frame-" in png.headers["content-disposition"]
    img = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_UNCHANGED)
    frame_id = int(png.headers["x-frame-id"])
    latest = client.station.frames.latest
    assert img.shape == (1024, 1280) and img.dtype == np.uint8
    if latest.frame_id == frame_id:  # lossless: the very pixels the camera gave
        assert np.array_equal(img, latest.frame.image)
    hist = client.get("/api/v1/history?limit=50", headers=V).json()
    audit = client.get("/api/v1/history.csv?table=audit&limit=50", headers=V)
    assert audit.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(audit.text)))
    newest = hist["audit"]
    ids = [int(r["id"]) for r in rows]
    assert ids == sorted(ids) and len(newest) <= len(ids) <= 50  # oldest first
    # The station runs on between the two requests: events landing meanwhile shift the CSV's
    # window of the newest 50; those in both read the same.
    by_id = {int(r["id"]): r for r in rows}
    common = [e for e in newest if e["id"] in by_id]
    assert len(common) >= min(len(newest), 25) and common == newest[:len(common)]
    assert all(json.loads(by_id[e["id"]]["detail"]) == e["detail"] for e in common)
    from datetime import datetime  # each row's time is its ts, as a spreadsheet reads it

    assert all(abs(datetime.fromisoformat(r["time"]).timestamp() - float(r["ts"])) < 1e-3 for r in rows)
    assert list(rows[0])[:3] == ["time", "id", "ts"]
    steps = client.get("/api/v1/history.csv?table=steps", headers=V)
    step_rows = list(csv.DictReader(io.StringIO(steps.text)))
    assert len(step_rows) == len(client.station.loop.history)
    for row, step in zip(step_rows, client.station.loop.history):
        assert float(row["before.angle_deg"]) == pytest.approx(step["before"]["angle_deg"])
        assert abs(datetime.fromisoformat(row["time"]).timestamp() - step["ts"]) < 1e-3
        assert "surprise_beyond.angle_deg" in row and "tolerance.angle_deg" not in row
    assert client.get("/api/v1/history.csv?table=nonsense", headers=V).status_code == 422
    assert client.get("/api/v1/history.csv").status_code == 401


def test_stream_pushes_measurements_and_frames(client):
    with client.websocket_connect("/api/v1/stream?token=v") as ws:
        ids = []
        for _ in range(3):
            meta = ws.receive_json()
            jpeg = ws.receive_bytes()
            ws.send_text("ack")
            assert meta["type"] == "frame" and jpeg[:2] == b"\xff\xd8"
            assert set(meta) >= {"frame_id", "timestamp", "measurement", "status", "proposal"}
            ids.append(meta["frame_id"])
        assert ids == sorted(ids) and len(set(ids)) == 3
    from starlette.websockets import WebSocketDisconnect
    with pytest.raises(WebSocketDisconnect) as exc:
        with client.websocket_connect("/api/v1/stream?token=bad") as ws:
            ws.receive_text()
    assert exc.value.code == 4401


def test_measure_upload(client, station_frame, monkeypatch):
    monkeypatch.setitem(client.app.state.limits, "measure", RateLimit(1000.0, 1000))  # the limit has its own test
    image, beams = station_frame
    ok, png = cv2.imencode(".png", image)
    r = client.post("/api/v1/measure", headers=V, files={"image": ("f.png", png.tobytes(), "image/png")})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["image"] == "f.png" and all(c["found"] for c in body["cylinders"])
    cal = json.dumps(client.station.calibration.to_dict()).encode()
    r = client.post("/api/v1/measure?method=corners", headers=V,
                    files={"image": ("f.png", png.tobytes()), "calibration": ("cal.json", cal)})
    assert r.json()["cylinders"][0]["method"] == "corners"
    assert client.post("/api/v1/measure", headers=V, files={"image": ("x.txt", b"hello")}).status_code == 415
    _, small = cv2.imencode(".png", np.zeros((10, 10), np.uint8))
    r = client.post("/api/v1/measure", headers=V, files={"image": ("s.png", small.tobytes())})
    assert r.status_code == 422 and "10x10" in r.json()["detail"]
    r = client.post("/api/v1/measure", headers=V, files={"image": ("f.png", png.tobytes()), "calibration": ("c.json", b"{}")})
    assert r.status_code == 422 and "camera" in r.json()["detail"]
    assert client.post("/api/v1/measure?method=magic", headers=V, files={"image": ("f.png", png.tobytes())}).status_code == 422
    assert client.post("/api/v1/measure", headers=V).status_code == 422
    # A calibration is small: 2 MiB of one (valid JSON, small objects) is refused unparsed.
    big = b'{"camera": [' + b'{"a": 1},' * (2 * 2**20 // 9) + b'{}]}'
    r = client.post("/api/v1/measure", headers=V, files={"image": ("f.png", png.tobytes()), "calibration": ("c.json", big)})
    assert r.status_code == 413 and "calibration 'c.json'" in r.json()["detail"]
    monkeypatch.setattr(routes.measure, "MAX_UPLOAD_BYTES", 1000)
    assert client.post("/api/v1/measure", headers=V, files={"image": ("f.png", png.tobytes())}).status_code == 413


def test_openapi_documents_the_api(client):
    spec = client.get("/openapi.json").json()
    for path in ("/api/v1/status", "/api/v1/proposal/{proposal_id}/approve", "/api/v1/estop", "/api/v1/measure"):
        assert path in spec["paths"]
    page = client.get("/docs").text  # served with its own assets: nothing from a CDN
    assert "/docs-static/swagger-ui-bundle.js" in page and "cdn" not in page.lower()
    for asset in ("swagger-ui-bundle.js", "swagger-ui.css"):
        assert client.get(f"/docs-static/{asset}").status_code == 200
