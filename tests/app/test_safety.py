"""What a hostile or careless client, or a failing device, must not do to the station: each
finding of the safety review, against the running simulated station."""

import asyncio
import json
import math
import os
import struct
import threading
import time
import zlib

import numpy as np
import pytest

from app.api.tokens import Principal, Role, TokenError, Tokens
from app.api.guard import JSON_BYTES, HeavyWork, RateLimit, RequestGuard
from app.config import AuthConfig, StationConfig
from app.loop import State
from app.refusals import Conflict
from app.station import Station
from hardware.protocol import HEARTBEAT_BYTE
from tests.app.conftest import A, O, V, served_station, wait_until

@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with served_station(tmp_path_factory.mktemp("data"), seed=3) as c:
        yield c


@pytest.fixture
def released(client):
    """Leave the station measuring (not e-stopped, not in fault) after the test."""
    yield client
    loop = client.station.loop
    if loop.state in (State.ESTOPPED, State.FAULT):
        for _ in range(50):
            try:
                loop.release("test")
                break
            except Conflict:
                time.sleep(0.1)
    assert loop.state not in (State.ESTOPPED, State.FAULT), loop.reason


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header says width x height and whose data is one tiny compressed run:
    a few hundred bytes that would decode to width * height bytes."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 4096, 9)) + \
        chunk(b"IEND", b"")


def test_a_decompression_bomb_is_refused_from_its_header(client):
    bomb = _png_header_only(32767, 32767)
    assert len(bomb) < 2000
    r = client.post("/api/v1/measure", headers=V, files={"image": ("bomb.png", bomb, "image/png")})
    assert r.status_code == 422 and "32767x32767" in r.json()["detail"] and "1280x1024" in r.json()["detail"]
    unknown = b"GIF89a" + bytes(100)
    r = client.post("/api/v1/measure", headers=V, files={"image": ("x.gif", unknown)})
    assert r.status_code == 415 and "header" in r.json()["detail"]


def test_an_uploaded_calibration_cannot_claim_a_giant_camera(client):
    # The image-size limit is the calibration's camera: one claiming 32767 x 32767 px would
    # let a bomb through to the decoder; it is refused, naming the field and the limit.
    cal = client.station.calibration.to_dict()
    cal["camera"] = {**cal["camera"], "width": 32767, "height": 32767}
    bomb = _png_header_only(32767, 32767)
    r = client.post("/api/v1/measure", headers=V, files={"image": ("bomb.png", bomb, "image/png"),
                                                          "calibration": ("big.json", json.dumps(cal).encode())})
    assert r.status_code == 422, r.text
    assert "camera.width, camera.height" in r.json()["detail"] and "megapixels" in r.json()["detail"]


def _pid() -> int:
    return os.getpid()


def _die() -> None:
    os._exit(3)  # the worker killed (out of memory, a signal)


def test_heavy_work_runs_in_a_worker_process_that_is_replaced_when_it_dies():
    from fastapi import HTTPException

    heavy = HeavyWork()

    async def scenario():
        first = await heavy.run(_pid, process=True)
        again = await heavy.run(_pid, process=True)
        with pytest.raises(HTTPException) as died:
            await heavy.run(_die, process=True)
        replaced = await heavy.run(_pid, process=True)
        return first, again, died.value, replaced

    try:
        first, again, died, replaced = asyncio.run(scenario())
    finally:
        heavy.close()
    assert first != os.getpid() and again == first  # one worker process, not this one, kept
    assert died.status_code == 503 and "worker" in died.detail
    assert replaced not in (first, os.getpid())  # a new worker took its place


def test_the_estop_needs_neither_the_thread_pool_nor_the_heavy_worker(released, monkeypatch):
    client = released
    gate = threading.Event()
    # Every sync route's thread waits on the gate (history reads the audit log) and the heavy
    # worker is busy with GLB exports: 45 of the first (more than the pool's 40 threads) and
    # 3 of the second (its worker and its queue).
    monkeypatch.setattr(client.station.audit, "events", lambda **kw: (gate.wait(20), [])[1])
    monkeypatch.setattr(client.station.scene, "glb", lambda: (gate.wait(20), b"")[1])
    # As many clients would: each with a token of its own (one token's downloads are limited,
    # and its heavy requests one at a time: test_every_route_is_limited..., test_one_heavy...).
    for name in ("api", "downloads", "scene"):
        monkeypatch.setitem(client.app.state.limits, name, RateLimit(1000.0, 1000))
    viewers = {f"viewer-{i}".encode(): Principal(Role.VIEWER, f"viewer-{i}") for i in range(4)}
    tokens = client.app.state.tokens
    client.app.state.tokens = Tokens({**tokens.by_token, **viewers})  # put back below
    bearer = lambda i: {"Authorization": f"Bearer viewer-{i}"}  # noqa: E731
    results = []
    threads = [threading.Thread(target=lambda: results.append(client.get("/api/v1/history", headers=V).status_code))
               for _ in range(45)]
    threads += [threading.Thread(target=lambda i=i: results.append(
        client.get("/api/v1/scene.glb", headers=bearer(i)).status_code)) for i in range(3)]
    for t in threads:
        t.start()
    try:
        deadline = time.monotonic() + 10
        while client.app.state.heavy.free() and time.monotonic() < deadline:  # the worker and its queue fill
            time.sleep(0.01)
        busy = client.get("/api/v1/scene.glb", headers=bearer(3))
        assert busy.status_code == 503 and "busy" in busy.json()["detail"]
        r = client.post("/api/v1/estop", headers=V)
        assert r.status_code == 200 and r.json()["state"] == "estopped"
        # Answered while every other request still waits: it waited for none of them.
        assert client.station.loop.state == State.ESTOPPED and results == []
    finally:
        gate.set()
        for t in threads:
            t.join()
        client.app.state.tokens = tokens
    assert results.count(200) == 48


def test_request_bodies_capped_and_tokens_checked_before_reading():
    reads = []

    async def app(scope, receive, send):  # stands for FastAPI: reads the whole body
        while True:
            message = await receive()
            reads.append(len(message.get("body", b"")))
            if not message.get("more_body"):
                break
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    guard = RequestGuard(app, tokens=lambda: Tokens.of({"o": Role.OPERATOR}))

    def call(headers, chunks):
        import asyncio
        sent = []
        parts = iter(chunks)

        async def receive():
            chunk = next(parts, b"")
            return {"type": "http.request", "body": chunk, "more_body": chunk != b""}

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "method": "PUT", "path": "/api/v1/config", "query_string": b"",
                 "headers": [(k.encode(), v.encode()) for k, v in headers.items()]}
        asyncio.run(guard(scope, receive, send))
        return sent[0]["status"], json.loads(sent[1]["body"]) if sent[0]["status"] != 200 else None

    big = str(200 * 2**20)
    assert call({"content-length": big}, [])[0] == 413  # said: refused unread
    status, body = call({"content-length": "10"}, [b"0123456789"])
    assert status == 401 and reads == []  # no token: refused unread
    status, body = call({"transfer-encoding": "chunked", "authorization": "Bearer o"},
                        [b"x" * 4096] * (JSON_BYTES // 4096 + 2))
    assert status == 413 and sum(reads) <= JSON_BYTES + 4096  # streamed: cut off at the limit
    reads.clear()
    assert call({"content-length": "2", "authorization": "Bearer o"}, [b"{}"])[0] == 200


def test_a_body_that_stalls_or_trickles_is_cut():
    """An upload held open (nothing sent, or a byte now and then) is cut with 408, without
    the route waiting on it for longer than the guard's limits."""
    import asyncio

    async def app(scope, receive, send):  # reads the whole body, as FastAPI does
        while (await receive()).get("more_body"):
            pass
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    guard = RequestGuard(app, tokens=lambda: Tokens.of({"o": Role.OPERATOR}), body_idle_s=0.05, body_deadline_s=0.3)

    def call(pause_s):
        sent = []

        async def receive():  # one byte every pause_s, never the last
            await asyncio.sleep(pause_s)
            return {"type": "http.request", "body": b"x", "more_body": True}

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "method": "PUT", "path": "/api/v1/config", "query_string": b"",
                 "headers": [(b"transfer-encoding", b"chunked"), (b"authorization", b"Bearer o")]}
        asyncio.run(guard(scope, receive, send))
        return sent[0]["status"], json.loads(sent[1]["body"])["detail"]

    status, detail = call(pause_s=1.0)  # stalls: nothing within the idle limit
    assert status == 408 and "did not come in time" in detail
    status, detail = call(pause_s=0.01)  # trickles: each byte in time, the whole never
    assert status == 408


@pytest.mark.parametrize("body", [
    {"limits": {"max_step_deg": "NaN"}}, {"limits": {"max_step_mm": "Infinity"}},
    {"alignment": {"angle_tol_deg": "nan"}}, {"alignment": {"hold": "Z"}},
    {"alignment": {"target_mm": [0, 0, "inf"]}}, {"limits": {"workspace_min_mm": [0, "-Infinity", 0]}},
])
def test_config_refuses_non_finite_numbers_and_unknown_labels(client, body):
    before = client.station.loop.settings.limits
    r = client.put("/api/v1/config", headers=A, json=body)
    assert r.status_code == 422, r.text
    assert client.station.loop.settings.limits == before and client.station.loop.state != State.FAULT


@pytest.mark.parametrize("raw", [b'{"auto": "yes"}', b'{"auto": 1.0}', b'{"auto": 1}', b'{"auto": NaN}',
                                 b'{"alignment_mode": "sideways"}', b'{"method": "guess"}', b'{"hold": "Z"}'])
def test_mode_is_strict(client, raw):
    r = client.put("/api/v1/mode", headers={**O, "content-type": "application/json"}, content=raw)
    assert r.status_code == 422, r.text
    assert isinstance(r.json()["detail"], str)
    assert client.station.loop.auto is False


def test_any_token_bytes_are_a_clean_401(client):
    for token in ("n\u00e9e", "\u2603" * 20, "a" * 5000):
        r = client.get("/api/v1/status", headers={"Authorization": f"Bearer {token}".encode()})
        assert r.status_code == 401


def test_short_and_named_tokens(monkeypatch):
    for name in ("VIEWER", "OPERATOR", "ADMIN"):
        monkeypatch.delenv(f"TRUSSALIGN_{name}_TOKEN", raising=False)
    with pytest.raises(TokenError, match="auth.operator_token: a token needs 16"):
        Tokens.from_env(AuthConfig(operator_token="short"))
    tokens = Tokens.from_env(AuthConfig.model_validate(
        {"tokens": [{"name": "ana", "role": "operator", "token": "ana-secret-token-1"}]}))
    assert tokens.generated_operator is None
    assert tokens.principal("ana-secret-token-1").name == "ana"


def test_rate_limit_per_token(client, monkeypatch):
    monkeypatch.setitem(client.app.state.limits, "measure", RateLimit(0.001, 2))
    codes = [client.post("/api/v1/measure", headers=V, files={"image": ("x.png", b"junk")}).status_code
             for _ in range(3)]
    assert codes[:2] == [415, 415] and codes[2] == 429
    assert client.post("/api/v1/measure", headers=O, files={"image": ("x.png", b"junk")}).status_code == 415


def test_every_route_is_limited_per_token_but_the_estop_and_the_status(released, monkeypatch):
    """A viewer looping on the downloads (the CSV over the audit log, the history) is
    refused beyond its bucket, on every route of the API; its e-stop and status still pass
    at once, and another token is not affected."""

    client = released
    # No hold before each refusal here (the suite's time): test_rate_limit_per_token holds one.
    monkeypatch.setitem(client.app.state.limits, "downloads", RateLimit(0.001, 3, tarpit_s=0.0))
    monkeypatch.setitem(client.app.state.limits, "api", RateLimit(0.001, 6, tarpit_s=0.0))
    codes = [client.get(path, headers=V).status_code
             for path in ("/api/v1/history.csv?table=steps", "/api/v1/history.csv?table=audit", "/api/v1/history",
                          "/api/v1/history")]
    assert codes[:3] == [200, 200, 200] and codes[3] == 429, codes
    r = client.get("/api/v1/history", headers=V)
    assert r.status_code == 429 and float(r.headers["retry-after"]) > 0 and "at most" in r.json()["detail"]
    # Five taken from the api bucket so far (the refused download too): one more, then 429.
    codes = [client.get("/api/v1/measurement", headers=V).status_code for _ in range(3)]
    assert codes == [200, 429, 429], codes
    assert client.get("/api/v1/status", headers=V).status_code == 200
    assert client.post("/api/v1/estop", headers=V).status_code == 200
    assert client.get("/api/v1/history", headers=O).status_code == 200  # another token, its own buckets


def test_one_heavy_request_per_token_at_a_time(released, monkeypatch):
    """A viewer with a GLB export in progress has its next heavy request refused (429) before
    its body is read, while another token's is taken."""
    client = released
    for name in ("scene", "measure"):
        monkeypatch.setitem(client.app.state.limits, name, RateLimit(1000.0, 1000))
    gate, started = threading.Event(), threading.Event()
    monkeypatch.setattr(client.station.scene, "glb", lambda: (started.set(), gate.wait(20), b"glb")[2])
    codes = []
    first = threading.Thread(target=lambda: codes.append(client.get("/api/v1/scene.glb", headers=V).status_code))
    first.start()
    try:
        assert started.wait(10)
        r = client.post("/api/v1/measure", headers=V, files={"image": ("x.png", b"junk")})
        assert r.status_code == 429 and "one at a time" in r.json()["detail"]
        assert client.post("/api/v1/measure", headers=O, files={"image": ("x.png", b"junk")}).status_code == 415
    finally:
        gate.set()
        first.join()
    assert codes == [200]
    assert client.post("/api/v1/measure", headers=V, files={"image": ("x.png", b"junk")}).status_code == 415


def test_the_audit_csv_is_streamed_a_page_at_a_time(released):
    """The CSV over the audit log reads it in pages (each a read of its own) and gives, oldest
    first, exactly the newest events as they were when it began."""
    import csv
    import io

    audit = released.station.audit
    for i in range(1234):
        audit.record("bench", n=i)
    newest = audit.events(limit=1100)
    pages = list(audit.pages(1100, size=500))
    assert [len(p) for p in pages] == [500, 500, 100]
    # Oldest first, one run of consecutive ids, the same events (the running station may
    # record one more between the two reads: the pages then end one later).
    flat = [e for p in pages for e in p]
    ids = [e["id"] for e in flat]
    assert ids == list(range(ids[0], ids[0] + 1100)) and ids[-1] >= newest[0]["id"]
    same = {e["id"]: e for e in newest}
    assert all(e == same[e["id"]] for e in flat if e["id"] in same) and len(same.keys() & set(ids)) >= 1000
    r = released.get("/api/v1/history.csv?table=audit&limit=1100", headers=O)
    rows = list(csv.DictReader(io.StringIO(r.text)))
    ids = [int(row["id"]) for row in rows]
    assert ids == sorted(ids) and ids[-1] >= newest[0]["id"] and len(rows) == 1100


def _proposal(station, timeout=20.0):
    assert station.loop.wait_for(lambda l: l.current_proposal() is not None, timeout), station.loop.reason
    return station.loop.current_proposal()


@pytest.mark.slow
def test_camera_loss_faults_the_station_and_refuses_approval(released):
    st = released.station
    p = _proposal(st)
    st.sim.camera.loss = (time.time(), time.time() + 1e9)  # unplugged
    try:
        assert st.loop.wait_for(lambda l: l.state == State.FAULT, st.loop.settings.loop.max_frame_age_s + 2)
        assert "no frame" in st.loop.reason
        r = released.post(f"/api/v1/proposal/{p.id}/approve", headers=O)
        assert r.status_code == 409 and "fault" in r.json()["detail"]
        status = released.get("/api/v1/status", headers=V).json()
        assert status["state"] == "fault" and status["frame_age_ms"] > 1000 * st.loop.settings.loop.max_frame_age_s
        assert status["camera"]["connected"] is False
    finally:
        st.sim.camera.loss = None
    assert st.loop.wait_for(lambda l: l.frame_age_s < 1.0, 5)
    assert all(m.completed is False for m in st.sim.controller.executed) or not st.sim.controller.executed


@pytest.mark.slow  # it waits out seconds of renders slower than the frame watchdog
def test_a_slow_render_is_a_slow_camera_not_a_lost_one(tmp_path, monkeypatch):
    """A simulated camera whose render takes longer than the frame watchdog's limit (a loaded
    machine) makes the station slow, not faulted: the frame arrives and is measured. A
    camera that stops delivering still faults within the limit (the camera-loss tests)."""
    import hardware.sim.camera as sim_camera

    st = Station(StationConfig(), tmp_path).start()
    try:
        st.frames.fresh(0.0)
        limit = st.loop.settings.loop.max_frame_age_s
        render = sim_camera.render_radiance

        def slow(scene, lit):
            time.sleep(limit + 1.5)
            return render(scene, lit)

        monkeypatch.setattr(sim_camera, "render_radiance", slow)
        after = time.monotonic()
        st.lighting.set(frozenset({"L1", "L2"}))  # a light not rendered yet: the camera renders it, slowly
        m = st.frames.fresh(after, timeout_s=20 * limit, lit=frozenset({"L1", "L2"}))
        assert m.frame.made_s > limit  # it was slow, and said so
        assert st.loop.state != State.FAULT, st.loop.reason
        monkeypatch.setattr(sim_camera, "render_radiance", render)
        st.sim.camera.loss = (time.time(), time.time() + 1e9)  # then unplugged: lost within the limit
        assert st.loop.wait_for(lambda l: l.state == State.FAULT, limit + 2 * (limit + 1.5) + 3), st.loop.reason
        assert "no frame" in st.loop.reason
    finally:
        st.stop()


def test_a_method_change_makes_the_proposal_stale(released):
    st = released.station
    p = _proposal(st)
    assert released.put("/api/v1/mode", headers=O, json={"method": "corners"}).status_code == 200
    try:
        assert released.post(f"/api/v1/proposal/{p.id}/approve", headers=O).status_code == 409
    finally:
        released.put("/api/v1/mode", headers=O, json={"method": "fit"})


def test_sim_faults_from_the_config(tmp_path):
    cfg = StationConfig.model_validate({"sim": {"faults": {"ignore_estop_bytes": 1, "camera_loss_at_s": 60.0,
                                                           "drop_rx": 0.01}}})
    st = Station(cfg, tmp_path).start()
    try:
        assert st.sim.controller.faults.ignore_estop_bytes == 1 and st.sim.controller.faults.drop_rx == 0.01
        assert math.isclose(st.sim.camera.loss[0] - time.time(), 60.0, abs_tol=5.0)
    finally:
        st.stop()
    with pytest.raises(Exception, match="sim.faults"):
        StationConfig.model_validate({"sim": {"faults": {"drop_rx": 2.0}}})
    assert np.isfinite(cfg.sim.faults.camera_loss_for_s)


def test_the_3d_view_has_one_door(tmp_path):
    # viser listens on loopback; the page's connection goes through the server, with a token
    # and this server's own Origin; the share tunnel is refused.
    import viser

    from app.serve import free_port

    from app.api.tokens import Tokens as T
    from fastapi.testclient import TestClient
    from app.api.main import create_app
    from starlette.websockets import WebSocketDisconnect

    port = free_port()
    st = Station(StationConfig(), tmp_path, viser=("0.0.0.0", port)).start()
    try:
        assert st.scene.server.get_host() == "127.0.0.1"
        assert st.scene.server.request_share_url() is None
        with TestClient(create_app(st, T.of({"v": Role.VIEWER}))) as c:
            assert c.get("/api/v1/viser", headers=V).json() == {"port": port, "page": "/viser/"}
            assert c.get("/viser/").status_code == 200
            proto = [f"viser-v{viser.__version__}"]
            with pytest.raises(WebSocketDisconnect) as closed:
                with c.websocket_connect("/api/v1/viser/ws", subprotocols=proto) as ws:
                    ws.receive_bytes()
            assert closed.value.code == 4401
            with pytest.raises(WebSocketDisconnect) as closed:
                with c.websocket_connect("/api/v1/viser/ws?token=v", subprotocols=proto,
                                         headers={"origin": "http://evil.example"}) as ws:
                    ws.receive_bytes()
            assert closed.value.code == 4403
            with c.websocket_connect("/api/v1/viser/ws?token=v&view=page-1", subprotocols=proto,
                                     headers={"origin": "http://testserver"}) as ws:
                assert len(ws.receive_bytes()) > 0  # viser's own messages, relayed
                # The page paces its own view by the id it gave the relay; nothing else.
                pace = lambda body: c.post("/api/v1/viser/pace", headers={**V, "Content-Type": "application/json"},
                                           content=body)
                assert pace('{"view": "page-1", "seconds": 2}').status_code == 204
                assert c.app.state.viser_paces["page-1"] == 2.0
                r = pace('{"view": "page-2", "seconds": 2}')
                assert r.status_code == 404 and "page-2" in r.json()["detail"]
                for bad in ("NaN", "-1", "1e9"):
                    r = pace(f'{{"view": "page-1", "seconds": {bad}}}')
                    assert r.status_code == 422 and "seconds" in r.text, bad
                assert c.app.state.viser_paces["page-1"] == 2.0
            assert c.post("/api/v1/viser/pace", headers=V, json={"view": "page-1", "seconds": 0}).status_code == 404
        # Straight to viser's port, as a page of any site could (a browser sets no header of
        # its own on a handshake): refused, its files and its WebSocket alike.
        import urllib.error
        import urllib.request

        import websockets.sync.client
        from websockets.exceptions import InvalidStatus

        from app.scene3d import RELAY_HEADER

        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10)
        assert refused.value.code == 403
        with pytest.raises(InvalidStatus) as refused:
            websockets.sync.client.connect(f"ws://127.0.0.1:{port}", subprotocols=proto,
                                           origin="http://evil.example", open_timeout=10)
        assert refused.value.response.status_code == 403
        with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", subprotocols=proto, open_timeout=10,
                                            additional_headers={RELAY_HEADER: st.scene.secret}) as ws:
            assert len(ws.recv(timeout=10)) > 0  # the relay's own way in
    finally:
        st.stop()


def test_serve_does_not_start_when_the_3d_views_port_is_taken(tmp_path):
    """viser would move to the next free port, and the relay would connect to whatever holds
    the one asked for: the station refuses to start instead, naming the port."""
    import socket

    from app.serve import free_port

    port = free_port()
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", port))
        squatter.listen()
        with pytest.raises(OSError, match=f"could not take port {port}"):
            Station(StationConfig(), tmp_path, viser=("127.0.0.1", port)).start()


def test_a_dead_frame_thread_is_a_fault_not_a_healthy_status(tmp_path):
    st = Station(StationConfig.model_validate({"loop": {"stable_frames": 4}}), tmp_path).start()
    try:
        st.frames.fresh(0.0)

        def crash(timeout_s=5.0):
            raise RuntimeError("camera driver crashed")

        st.camera.read = crash
        assert st.loop.wait_for(lambda l: l.state == State.FAULT, st.loop.settings.loop.max_frame_age_s + 3), st.loop.reason
        deadline = time.monotonic() + 3
        while st.frames.alive and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not st.frames.alive and "camera driver crashed" in st.frames.error
        # Shown as it is: fault (its reason the dead thread, or the frames it stopped), the error listed.
        from app.api.hub import FrameHub
        from app.api.status import status_of
        status = status_of(st, FrameHub(frames=st.frames, loop=st.loop, camera=st.calibration.camera, status=None))
        assert status.state == "fault" and any("camera driver crashed" in e for e in status.errors)
    finally:
        st.stop()


@pytest.mark.slow
def test_a_full_disk_under_the_audit_log_stops_nothing_but_the_moves_it_cannot_record(released):
    # SQLite's own "database or disk is full" (SQLITE_FULL), as a full filesystem gives it:
    # the audit log may grow no further than it is.
    st = released.station
    p = _proposal(st)
    db = st.audit._db
    db.execute(f"PRAGMA max_page_count = {db.execute('PRAGMA page_count').fetchone()[0]}")
    try:
        for size in (2000, 200, 20, 0):  # what fits is filled, down to the smallest event
            while st.audit.record("filler", text="x" * size):
                pass
        moves_before = len(st.sim.controller.executed)
        r = released.post(f"/api/v1/proposal/{p.id}/approve", headers=O)
        assert r.status_code == 503 and "database or disk is full" in r.json()["detail"], r.text
        assert len(st.sim.controller.executed) == moves_before  # an approval not recorded is not taken
        r = released.post("/api/v1/estop", headers=V)
        assert r.status_code == 200 and r.json()["state"] == "estopped"
        status = released.get("/api/v1/status", headers=V).json()
        assert status["estop"] and status["audit"]["writing"] is False and status["audit"]["lost"] >= 2
        assert any("database or disk is full" in e for e in status["errors"])
        time.sleep(0.6)  # past the release hold-off after an e-stop
        r = released.post("/api/v1/estop/release", headers=O)
        assert r.status_code == 200 and r.json()["state"] == "measuring", r.text
        frame = st.frames.latest.frame_id
        assert st.loop.wait_for(lambda l: st.frames.latest.frame_id > frame + 3, 10)  # the frame thread lives
        assert st.frames.alive and st.loop.state != State.FAULT
    finally:
        db.execute("PRAGMA max_page_count = 1073741823")
    lost = st.audit.lost
    assert st.audit.record("space", note="back") > 0
    status = released.get("/api/v1/status", headers=V).json()
    assert status["audit"]["writing"] is True and status["audit"]["lost"] == lost  # what was lost stays said


@pytest.mark.slow
def test_a_controller_that_stops_reading_is_a_fault_and_stalls_not_the_estop(released):
    # A hung board whose port stays open, mid-move: it reads nothing, so the host's writes
    # block once the line's buffer is full (its own dead-man halts a motion: firmware tests).
    st = released.station
    link, c = st.controllers.controllers[0], st.sim.controller
    p = _proposal(st)
    assert released.post(f"/api/v1/proposal/{p.id}/approve", headers=O).status_code == 202
    assert st.loop.wait_for(lambda l: l.state == State.EXECUTING, 10), st.loop.reason
    c.faults.hang_at_s = time.monotonic() - c.started
    try:
        assert st.loop.wait_for(lambda l: l.state == State.FAULT, 15), st.loop.reason
        assert "does not answer" in st.loop.reason, st.loop.reason
        status = released.get("/api/v1/status", headers=V).json()
        assert "does not answer" in status["controllers"][0]["unresponsive"]
        # A write that blocks on the full line (heartbeat bytes, which a controller ignores),
        # holding the link's write lock for as long as it blocks:
        link._line._port.write_timeout = 30.0
        writer = threading.Thread(target=lambda: link._write(HEARTBEAT_BYTE * 65536), daemon=True)
        writer.start()
        wait_until(lambda: link._line._write_lock.locked(), 5.0, "the blocked write")
        r = released.post("/api/v1/estop", headers=V)
        assert r.status_code == 200 and r.json()["state"] == "estopped"
        assert writer.is_alive() and link._line._write_lock.locked()  # answered while the write still blocked
    finally:
        c.faults.hang_at_s = None
    writer.join(timeout=30)
    assert not writer.is_alive()
    link._line._port.write_timeout = link.write_timeout_s
    wait_until(lambda: not link.unresponsive and link.estop_confirmed, 10.0, "the controller heard again")


@pytest.mark.slow
def test_a_consumer_failing_on_every_frame_is_one_fault_not_an_audit_flood(tmp_path):
    from app.frames import FAILING_FRAMES

    # (Frames may come late on a busy machine: this test is not about their age.)
    st = Station(StationConfig.model_validate({"loop": {"stable_frames": 4, "max_frame_age_s": 20.0}}), tmp_path).start()
    try:
        st.frames.fresh(0.0)

        def broken(measured):
            raise ValueError("a consumer that cannot take this frame")

        st.frames.subscribe(broken)
        assert st.loop.wait_for(lambda l: l.state == State.FAULT, 30), st.loop.reason
        assert "a consumer that cannot take this frame" in st.loop.reason
        import re
        assert int(re.search(r"\((\d+) frames in a row\)", st.loop.reason).group(1)) >= FAILING_FRAMES
        first = st.frames.latest.frame_id
        wait_until(lambda: st.frames.latest.frame_id > first + FAILING_FRAMES, 30, "more frames")
        errors = st.audit.events(kind="pipeline_error", limit=100)
        assert len(errors) == 1 and "broken" in errors[0]["detail"]["error"]  # recorded once, not per frame
        assert st.frames.alive  # the other consumers still get every frame
    finally:
        st.stop()


def test_every_answer_carries_the_security_headers_and_the_png_is_made_once_per_frame(client):
    for path, headers in (("/", {}), ("/api/v1/status", V), ("/api/v1/status", {})):
        r = client.get(path, headers=headers)
        assert r.headers["referrer-policy"] == "no-referrer" and r.headers["x-frame-options"] == "SAMEORIGIN"
        assert r.headers["content-security-policy"] == "frame-ancestors 'self'"
        assert r.headers["x-content-type-options"] == "nosniff"
    st = client.station
    wait_until(lambda: st.frames.latest)
    first = client.get("/api/v1/frame.png", headers=V)
    cached = client.app.state.hub._png
    again = client.get("/api/v1/frame.png", headers=V)
    assert cached[0] == int(first.headers["x-frame-id"]) and client.app.state.hub._png[0] == int(again.headers["x-frame-id"])
    if first.headers["x-frame-id"] == again.headers["x-frame-id"]:
        assert client.app.state.hub._png is cached and again.content == cached[1]  # the same frame: not encoded again


@pytest.mark.slow
def test_a_station_whose_controller_hangs_stops_without_asking_it(tmp_path):
    # Asking a controller that reads nothing to STOP would wait out every retry: the station
    # says which arms it could not halt (their controller's dead-man halts them) and stops.
    st = Station(StationConfig.model_validate({"sim": {"faults": {"hang_at_s": 2.0}}}), tmp_path).start()
    try:
        assert st.loop.wait_for(lambda l: "does not answer" in l.reason, 20), st.loop.reason
    finally:
        st.stop()
    assert any(e.startswith("arms L, K not halted at stop: controller sim://") and "does not answer" in e
               for e in st.stop_errors), st.stop_errors
