"""The live 3-D view, read from the viser server's own handles: framed on the beams, faint
planes, no frustum until asked and each viewer's switches its own, one handle per beam
updated in place, the proposal's arcs at their real angle and its translations chained and
clear of the beam."""

import math
import time

import numpy as np
import pytest

from app.config import StationConfig
from app.scene3d import MM
from app.station import Station
from app.serve import free_port
from tests.app.conftest import wait_until


def _line_distance(p, a, d):
    v = p - a
    return float(np.linalg.norm(v - (v @ d) * d))


@pytest.fixture
def station(tmp_path):
    # Small step limits: the rotation and the translation each split in parts, to chain.
    config = StationConfig.model_validate({"sim": {"seed": 5}, "loop": {"stable_frames": 4},
                                           "limits": {"max_step_deg": 2.0, "max_step_mm": 4.0}})
    st = Station(config, tmp_path / "data", viser=("127.0.0.1", free_port())).start()
    yield st
    st.stop()


def test_the_live_scene_is_framed_labelled_and_updated_in_place(station):
    scene = station.scene
    wait_until(lambda: scene._plan is not None and "L" in scene._beams, 30, "a plan in the scene")
    mesh = scene._beams["L"]["mesh"]
    frame = station.frames.latest.frame_id
    wait_until(lambda: station.frames.latest.frame_id > frame + 2, 10, "three more frames")
    time.sleep(3 * scene._period)
    assert scene._beams["L"]["mesh"] is mesh  # the same handle, moved, not a new mesh
    beams = {b.label: b for b in station.frames.latest.measurement.beams if b.found}
    mid = np.mean(beams["L"].axis_points_mm, axis=0)
    assert np.linalg.norm(np.asarray(mesh.position) / MM - mid) < 5.0
    assert "L" in scene._beams["L"]["label"].text and "deg" in scene._beams["L"]["label"].text
    # Framed on the beams: looking at their middle from in front of the camera.
    cam = scene.server.initial_camera
    centre = np.mean([np.mean(b.axis_points_mm, axis=0) for b in beams.values()], axis=0)
    assert np.linalg.norm(np.asarray(cam.look_at) / MM - centre) < 30.0 and cam.position[2] > 0

    plan = scene._plan
    kinds = [s.kind for s in plan.steps]
    assert kinds.count("rotate") >= 2 and kinds.count("translate") >= 2, kinds
    nodes = {n.name: n for n in scene._plan_nodes}
    assert "/plan/target_line" in nodes and "/plan/ghosts/L" in nodes and "/plan/ghosts/K" not in nodes  # K is held
    radius = beams["L"].radius_mm
    for i, step in enumerate(plan.steps):
        if step.kind == "rotate":
            # The arc is the one the beam's end sweeps: its chord is 2 R sin(angle / 2), R
            # the end's distance from G (the arc is lifted clear of the beam as a whole).
            arc = np.asarray(nodes[f"/plan/steps/{i}_arc"].points, float) / MM
            before = plan.axes_before[step.beam]
            chord = float(np.linalg.norm(arc[-1, 1] - arc[0, 0]))
            end = _ends(plan)[i]
            r = _line_distance(end, step.axis_point_mm, step.axis_direction)
            assert math.isclose(chord, 2 * r * math.sin(math.radians(abs(step.angle_deg)) / 2), rel_tol=1e-3), (chord, r)
            assert _line_distance(arc[0, 0], before.midpoint_mm, before.direction) > 1.5 * radius
    deg = sum(abs(s.angle_deg) for s in plan.steps if s.kind == "rotate")
    mm = float(np.linalg.norm(sum(s.vector_mm for s in plan.steps if s.kind == "translate")))
    assert nodes["/plan/steps/L_text"].text == f"L: rotate {deg:.2f} deg, move {mm:.1f} mm"
    moves = [(i, s) for i, s in enumerate(plan.steps) if s.kind == "translate"]
    for (i, s), (j, _) in zip(moves, moves[1:]):  # chained: each starts where the one before ends
        a = np.asarray(nodes[f"/plan/steps/{i}_move"].points, float)[0] / MM
        b = np.asarray(nodes[f"/plan/steps/{j}_move"].points, float)[0] / MM
        assert np.allclose(a[1], b[0], atol=0.01) and np.allclose(a[1] - a[0], s.vector_mm, atol=0.01)
    for i, s in moves:
        start = np.asarray(nodes[f"/plan/steps/{i}_move"].points, float)[0, 0] / MM
        assert _line_distance(start, plan.axes_before[s.beam].midpoint_mm, plan.axes_before[s.beam].direction) > 1.5 * radius


def viser_client(scene):
    """A viewer as viser's page is one, straight to viser as the relay connects: its version
    in the subprotocol, and its camera (viser counts a client in from its first camera)."""
    import msgspec
    import viser
    import websockets.sync.client

    from app.scene3d import RELAY_HEADER

    ws = websockets.sync.client.connect(f"ws://127.0.0.1:{scene.port}", open_timeout=10,
                                        subprotocols=[f"viser-v{viser.__version__}"],
                                        additional_headers={RELAY_HEADER: scene.secret})
    ws.send(msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 0.0], "fov": 1.0,
        "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640, "look_at": [0.0, 0.0, 1.0],
        "up_direction": [0.0, -1.0, 0.0]}))
    return ws


def test_each_viewer_switches_its_own_view(station):
    """Two viewers: each gets the faint planes and no frustum until it asks; one viewer's
    switches, clicked in its page, change its view only."""
    import msgspec

    scene = station.scene
    wait_until(lambda: scene._planes, 30, "the light planes")
    clients = [viser_client(scene) for _ in range(2)]
    try:
        wait_until(lambda: len(scene._views) == 2, 10, "two views")
        a, b = scene._views.values()
        for view in (a, b):
            assert not view.frustum.visible  # the frustum only on request
            assert len(view.planes) == len(scene._planes) and all(h.opacity <= 0.15 for h in view.planes)
        for switch, value in ((a.show_camera, True), (a.show_planes, False)):  # clicked in a's page
            clients[0].send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": switch._impl.uuid,
                                                    "updates": {"value": value}}))
        wait_until(lambda: a.show_camera.value and not a.show_planes.value, 10, "a's switches")
        # viser sets a switch's value, then calls its callbacks: their effect follows.
        wait_until(lambda: a.frustum.visible and not any(h.visible for h in a.planes), 10, "a's view switched")
        assert not b.frustum.visible and all(h.visible for h in b.planes) and b.show_camera.value is False
        wait_until(lambda: a.frustum.image is not None, 10, "the live image in a's frustum")
    finally:
        for c in clients:
            c.close()
    wait_until(lambda: not scene._views, 10, "the views gone with their viewers")


def _ends(plan):
    """Independently of the scene: each step's start position of its beam's end (40 mm past
    its last axis point), by applying the steps one after the other."""
    out = []
    state = {k: (a.midpoint_mm, a.direction, 0.5 * float(np.linalg.norm(a.points_mm[-1] - a.points_mm[0])))
             for k, a in plan.axes_before.items()}
    for s in plan.steps:
        mid, d, half = state[s.beam]
        out.append(mid + (half + 40.0) * d)
        R, t = s.matrix()
        state[s.beam] = (R @ mid + t, R @ d, half)
    return out


def test_a_paced_view_gets_every_message_in_order_in_batches():
    # The relay's pacing, on a queue for viser and a list for the browser: the first message
    # at once; while the pace is long, the next ones are held (none sent, none dropped);
    # a pace set back to zero lets them all through at once, in order.
    import asyncio

    from app.api.routes.scene import _paced

    async def run():
        upstream, sent, pace = asyncio.Queue(), [], [0.0]

        class Viser:
            recv = upstream.get

        async def send(m):
            sent.append(m)

        async def until(cond):
            while not cond():
                await asyncio.sleep(0.01)

        task = asyncio.ensure_future(_paced(Viser, send, lambda: pace[0]))
        upstream.put_nowait(b"1")
        await asyncio.wait_for(until(lambda: sent == [b"1"]), 10)
        pace[0] = 1000.0
        for m in (b"2", "3", b"4"):
            upstream.put_nowait(m)
        await asyncio.wait_for(until(upstream.empty), 10)  # taken into the batch
        await asyncio.sleep(0.3)  # past a re-read of the pace
        assert sent == [b"1"]
        pace[0] = 0.0
        await asyncio.wait_for(until(lambda: len(sent) == 4), 10)
        assert sent == [b"1", b"2", "3", b"4"]
        task.cancel()

    asyncio.run(run())
