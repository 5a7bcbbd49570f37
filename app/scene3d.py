"""The 3-D scene engineers inspect: shown live in viser and exported as GLB.

Camera frame, metres. The light planes (faint), the triangulated stripe points, the fitted
beams coloured by their direction uncertainty (green 0 to red 0.05 deg) and labelled, each
axis as a line, the target alignment line, the proposal's rotations (the arc each beam's
end sweeps, at its real angle) and translations (arrows, chained, above the beam), a ghost
of each beam where the proposal leaves it, each arm's base frame, a 100 mm bar and a
legend; the camera's frustum with its image on request. The live view keeps one handle
per item and updates it (pose, size, colour, points) rather than adding meshes anew; the
proposal's items change only with the proposal.
"""

from __future__ import annotations

import hmac
import http
import math
import secrets
import threading
import time
from contextlib import contextmanager
from typing import Iterator

import numpy as np
import trimesh

from app.frames import FramePipeline, MeasuredFrame
from app.loop import ApprovalLoop
from vision.calibration import Calibration
from vision.geometry import Transform, perpendicular_basis, rotation_about, unit
from vision.results import Measurement
from vision.planner import Plan, step_paths

MM = 1e-3
BEAM_MARGIN_MM = 60.0  # a beam is drawn this far past its outer light planes


def _cylinder(a: np.ndarray, b: np.ndarray, radius: float, colour, sections: int = 24) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, segment=np.array([a, b]), sections=sections)
    m.visual.face_colors = colour
    return m


def _arrow(a: np.ndarray, b: np.ndarray, radius: float, colour) -> trimesh.Trimesh:
    d = b - a
    length = float(np.linalg.norm(d))
    head = min(0.3 * length, 8 * radius)
    shaft_end = b - unit(d) * head
    cone = trimesh.creation.cone(radius=2.5 * radius, height=head, sections=16)
    z = np.array([0, 0, 1.0])
    axis = np.cross(z, unit(d))
    angle = math.acos(float(np.clip(unit(d) @ z, -1, 1)))
    T = np.eye(4)
    if np.linalg.norm(axis) > 1e-9:
        T[:3, :3] = rotation_about(axis, angle)
    elif unit(d) @ z < 0:
        T[:3, :3] = rotation_about(np.array([1.0, 0, 0]), math.pi)
    T[:3, 3] = shaft_end
    cone.apply_transform(T)
    cone.visual.face_colors = colour
    return trimesh.util.concatenate([_cylinder(a, shaft_end, radius, colour, 12), cone])


def _uncertainty_colour(sigma_deg: float | None, alpha: int = 255):
    t = 0.0 if sigma_deg is None else float(np.clip(sigma_deg / 0.05, 0, 1))
    return [int(255 * t), int(200 * (1 - t) + 40), 60, alpha]


def build(calibration: Calibration, measurement: Measurement | None, plan: Plan | None,
          T_cam_base: dict[str, Transform], radius_mm: float = 25.0) -> dict[str, trimesh.Trimesh | trimesh.PointCloud]:
    """The scene's geometry by name, in metres."""
    out: dict[str, trimesh.Trimesh | trimesh.PointCloud] = {}
    beams = {c.label: c for c in (measurement.beams if measurement else ()) if c.found}
    for plane in calibration.planes:
        beam = beams.get(plane.beam)
        centre = (np.asarray(beam.axis_points_mm)[[p.name for p in calibration.planes_of(plane.beam)].index(plane.name)]
                  if beam else plane.point)
        e1, e2 = perpendicular_basis(plane.normal)
        size = 120.0
        corners = np.array([centre + size * (sx * e1 + sy * e2) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        quad = trimesh.Trimesh(corners * MM, [[0, 1, 2], [0, 2, 3], [2, 1, 0], [3, 2, 0]], process=False)
        quad.visual.face_colors = [255, 60, 60, 28]
        out[f"planes/{plane.name}"] = quad
    for label, beam in beams.items():
        pts = np.asarray(beam.axis_points_mm)
        d = unit(np.asarray(beam.direction))
        mid = pts.mean(axis=0)
        half = beam.axis().half_span_mm + BEAM_MARGIN_MM
        a, b = (mid - half * d) * MM, (mid + half * d) * MM
        colour = _uncertainty_colour(beam.direction_sigma_deg, 200)
        out[f"beams/{label}"] = _cylinder(a, b, (beam.radius_mm or radius_mm) * MM, colour, 32)
        out[f"axes/{label}"] = _cylinder((mid - 2 * half * d) * MM, (mid + 2 * half * d) * MM, 0.0012, [30, 30, 30, 255], 8)
        stripe_pts = [p.points_mm for p in beam.stripes if len(p.points_mm)]
        if stripe_pts:
            cloud = trimesh.PointCloud(np.concatenate(stripe_pts) * MM, colors=[255, 255, 0, 255])
            out[f"points/{label}"] = cloud
    if plan is not None:
        axes_after = plan.axes_after
        for label in sorted({s.beam for s in plan.steps}):  # the beams that move
            ax = axes_after[label]
            pts = ax.points_mm
            mid, d = pts.mean(axis=0), unit(ax.direction)
            half = ax.half_span_mm + BEAM_MARGIN_MM
            out[f"ghosts/{label}"] = _cylinder((mid - half * d) * MM, (mid + half * d) * MM, radius_mm * MM,
                                               [120, 160, 255, 70], 32)
        line_dir = plan.reference if plan.reference is not None else next(iter(axes_after.values())).direction
        line_pt = plan.target_mm if plan.target_mm is not None else next(iter(axes_after.values())).points_mm.mean(axis=0)
        if plan.mode == "hold":
            held = [l for l in axes_after if all(s.beam != l for s in plan.steps)]
            if held:
                line_pt, line_dir = axes_after[held[0]].points_mm.mean(axis=0), axes_after[held[0]].direction
        out["target_line"] = _cylinder((line_pt - 600 * unit(line_dir)) * MM, (line_pt + 600 * unit(line_dir)) * MM,
                                       0.0015, [0, 200, 255, 255], 8)
        radii = {k: (b.radius_mm or radius_mm) for k, b in beams.items()}
        for i, (step, path) in enumerate(step_paths(plan)):
            lifted = (path + _lift(step.beam, plan, radii)) * MM
            if step.kind == "rotate":
                out[f"steps/{i}_rotate_{step.beam}"] = _path_arrow(lifted, [255, 60, 200, 255])
            else:
                out[f"steps/{i}_translate_{step.beam}"] = _arrow(lifted[0], lifted[-1], 0.0015, [255, 140, 0, 255])
    for label, T_cb in T_cam_base.items():
        frame = trimesh.creation.axis(origin_size=0.006, axis_length=0.08)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = T_cb.R, T_cb.t * MM
        frame.apply_transform(T)
        out[f"bases/{label}"] = frame
    return out


def _lift(beam: str, plan: Plan, radii: dict[str, float]) -> np.ndarray:
    """Where a beam's step arrows are drawn: clear of it, 1.8 radii above its axis (camera
    -y, perpendicular to the beam), so that they are not hidden inside it."""
    d = unit(plan.axes_before[beam].direction)
    up = np.array([0.0, -1.0, 0.0])
    up = up - (up @ d) * d
    n = float(np.linalg.norm(up))
    up = up / n if n > 1e-6 else perpendicular_basis(d)[0]
    return 1.8 * radii.get(beam, 25.0) * up


def _path_arrow(path_m: np.ndarray, colour) -> trimesh.Trimesh:
    """A polyline (metres) as thin cylinders, with an arrowhead at its end."""
    parts = [_cylinder(path_m[i], path_m[i + 1], 0.0015, colour, 8) for i in range(len(path_m) - 2)
             if np.linalg.norm(path_m[i + 1] - path_m[i]) > 1e-9]
    tail, tip = path_m[-2], path_m[-1]
    if np.linalg.norm(tip - tail) > 1e-9:
        parts.append(_arrow(tail, tip + 0.004 * unit(tip - tail), 0.0015, colour))
    return trimesh.util.concatenate(parts) if parts else _cylinder(path_m[0], path_m[0] + 1e-6, 0.0015, colour, 8)


def to_glb(geometry: dict) -> bytes:
    scene = trimesh.Scene()
    for name, geom in geometry.items():
        scene.add_geometry(geom, node_name=name.replace("/", "_"), geom_name=name.replace("/", "_"))
    return scene.export(file_type="glb")


class StationScene:
    """The scene of a running station, built on demand (``GET /scene.glb``).

    Args:
        calibration: The station's calibration (the light planes).
        frames: The frame pipeline (the newest measurement).
        loop: The approval loop (the open proposal, the arms' base poses).
        radius_mm: The beams' radius where the fit does not give one.
    """

    name = "scene"

    def __init__(self, *, calibration: Calibration, frames: FramePipeline, loop: ApprovalLoop, radius_mm: float):
        self.calibration, self.frames, self.loop, self.radius_mm = calibration, frames, loop, radius_mm
        self.error = ""

    def geometry(self) -> dict:
        latest = self.frames.latest
        proposal = self.loop.current_proposal()
        return build(self.calibration, latest.measurement if latest else None, proposal.plan if proposal else None,
                     self.loop.T_cam_base, self.radius_mm)

    def glb(self) -> bytes:
        return to_glb(self.geometry())

    def status(self) -> dict:
        return {"error": self.error}

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass


LEGEND = """**3-D scene** (camera frame, metres, y down)

- **beams**: the measured cylinders, green to red as their direction's sigma goes from 0 to 0.05 deg
- **yellow**: the triangulated stripe points; **red, faint**: the light planes
- **blue, translucent**: where the proposal leaves each moving beam
- **orange arrows**: its translations, chained, drawn above the beam; **magenta arcs**: its
  rotations, the arc each beam's end sweeps, at the real angle
- **cyan**: the alignment line; **axes**: the arms' base frames; **dark bar**: 100 mm
"""


def _wxyz_z_to(d: np.ndarray) -> np.ndarray:
    """The quaternion (w, x, y, z) that turns +z onto the unit vector ``d``."""
    z = np.array([0.0, 0.0, 1.0])
    axis, c = np.cross(z, d), float(np.clip(z @ d, -1.0, 1.0))
    n = float(np.linalg.norm(axis))
    if n < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0]) if c > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    half = 0.5 * math.acos(c)
    return np.concatenate([[math.cos(half)], math.sin(half) * axis / n])


class ClientView:
    """One viewer's switches, the camera's frustum (with the live image) and the light
    planes, and what they show, in that viewer's own scene: no viewer changes another's."""

    def __init__(self, client, fov: float, aspect: float):
        self.client = client
        self.show_camera = client.gui.add_checkbox("camera frustum and image", initial_value=False)
        self.show_planes = client.gui.add_checkbox("light planes", initial_value=True)
        self.frustum = client.scene.add_camera_frustum("/camera", fov=fov, aspect=aspect, scale=0.08, visible=False)
        self.planes: list = []
        self.show_camera.on_update(lambda _: setattr(self.frustum, "visible", self.show_camera.value))
        self.show_planes.on_update(lambda _: [setattr(h, "visible", self.show_planes.value) for h in self.planes])

    def add_planes(self, quads: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
        for name, vertices, faces in quads:
            self.planes.append(self.client.scene.add_mesh_simple(
                name, vertices, faces, color=(255, 60, 60), opacity=0.1, side="double",
                visible=self.show_planes.value))


class LiveScene(StationScene):
    """The same scene in viser, beside FastAPI on its own port, refreshed with the frames
    (at most ``rate_hz``), in a thread of its own. Framed on the beams when they are first
    found; the camera's frustum (with the live image) and the planes behind each viewer's
    own switches (``ClientView``)."""

    name = "viser"

    def __init__(self, *, host: str, port: int, rate_hz: float = 4.0, **kwargs):
        super().__init__(**kwargs)
        self.host, self.port = host, port
        self.secret = secrets.token_urlsafe(24)  # the relay's, sent as RELAY_HEADER
        self.server = None
        self._period = 1.0 / rate_hz
        self._stop = threading.Event()
        self._new = threading.Event()
        self._beams: dict[str, dict] = {}  # label -> its handles (mesh, axis, points, label)
        self._plan: Plan | None = None
        self._plan_nodes: list = []
        self._framed = False
        self._views: dict[int, ClientView] = {}  # viser's client id -> its view
        self._planes: list[tuple[str, np.ndarray, np.ndarray]] = []  # added where the stripes fall
        self._views_lock = threading.Lock()  # viser's thread adds views, the scene's adds planes
        self._thread = threading.Thread(target=self._run, name="viser-scene", daemon=True)
        self.frames.subscribe(self.on_frame)

    def on_frame(self, measured: MeasuredFrame) -> None:
        self._new.set()

    def start(self) -> None:
        import viser

        # Loopback only, and only for the station's relay (/api/v1/viser/ws: a token, the
        # Origin) with the secret it alone holds: a browser cannot set a header on a
        # WebSocket's handshake, so no page of any site reaches viser past the relay.
        with _relay_only(self.secret) as applied:
            self.server = viser.ViserServer(host="127.0.0.1", port=self.port, verbose=False)
        if not applied or self.server.get_port() != self.port:
            taken = self.server.get_port()
            self.server.stop()
            raise OSError(f"the 3-D view (viser) could not take port {self.port}: "
                          + (f"it is in use (viser moved to {taken}); choose another --port"
                             if applied else "viser no longer serves through websockets' serve(): relay check missing"))
        self.server.gui.configure_theme(show_share_button=False)
        # Its share button's request would open a public tunnel: refused, whoever sends it.
        self.server.request_share_url = lambda verbose=True: None
        self.server.scene.set_up_direction("-y")
        self._frame_on(np.array([0.0, 0.0, 500.0]), 400.0)  # until the beams are found
        self._add_static()
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(lambda client: self._views.pop(client.client_id, None))
        self._thread.start()

    def _connected(self, client) -> None:
        cam = self.calibration.camera
        with self._views_lock:
            view = ClientView(client, fov=2 * math.atan(cam.height / 2 / cam.matrix[1, 1]),
                              aspect=cam.width / cam.height)
            view.add_planes(self._planes)
            self._views[client.client_id] = view

    def _frame_on(self, centre_mm: np.ndarray, span_mm: float) -> None:
        """Look at ``centre_mm`` from above and in front of the beams (between them and the
        camera, a little to the side), from far enough to see ``span_mm`` across."""
        look = centre_mm * MM
        eye = look + max(0.35, 0.75 * span_mm * MM) * unit(np.array([0.2, -0.6, -0.6]))
        cam = self.server.initial_camera
        cam.up, cam.look_at, cam.position = (0.0, -1.0, 0.0), tuple(look), tuple(eye)
        for client in self.server.get_clients().values():
            client.camera.up_direction, client.camera.look_at, client.camera.position = (0.0, -1.0, 0.0), look, eye

    def _add_static(self) -> None:
        scene = self.server.scene
        self.server.gui.add_markdown(LEGEND)
        for label, T_cb in self.loop.T_cam_base.items():
            scene.add_frame(f"/bases/{label}", wxyz=_wxyz_of(T_cb.R), position=T_cb.t * MM, axes_length=0.08,
                            axes_radius=0.002)
            scene.add_label(f"/bases/{label}/name", f"arm {label} base", position=(0.0, 0.0, 0.0))
        self._scale = scene.add_line_segments("/scale/bar", np.zeros((1, 2, 3)), (40, 40, 40), thickness=0.002)
        self._scale_label = scene.add_label("/scale/label", "100 mm")

    def update(self) -> None:
        """Bring the scene to the newest measurement and the current plan."""
        latest = self.frames.latest
        m = latest.measurement if latest is not None else None
        found = {b.label: b for b in (m.beams if m else ()) if b.found}
        scene = self.server.scene
        if found and not self._framed:
            mids = np.array([np.mean(b.axis_points_mm, axis=0) for b in found.values()])
            ends = np.concatenate([np.asarray(b.axis_points_mm) for b in found.values()])
            self._frame_on(mids.mean(axis=0), float(np.ptp(ends, axis=0).max()) + 200.0)
            below = mids.mean(axis=0) + np.array([-50.0, 90.0, 0.0])
            self._scale.points = (np.array([[below, below + np.array([100.0, 0.0, 0.0])]]) * MM).astype(np.float32)
            self._scale_label.position = tuple(below * MM)
            planes = [("/" + name, np.asarray(quad.vertices), np.asarray(quad.faces)[:2])
                      for name, quad in build(self.calibration, m, None, {}).items() if name.startswith("planes/")]
            with self._views_lock:
                self._planes = planes
                for view in self._views.values():
                    view.add_planes(planes)
            self._framed = True
        for label, beam in found.items():
            pts = np.asarray(beam.axis_points_mm)
            d = unit(np.asarray(beam.direction))
            mid = pts.mean(axis=0)
            half = beam.axis().half_span_mm + BEAM_MARGIN_MM
            radius = (beam.radius_mm or self.radius_mm) * MM
            colour = tuple(_uncertainty_colour(beam.direction_sigma_deg)[:3])
            h = self._beams.get(label)
            if h is None:
                h = self._beams[label] = {
                    "mesh": scene.add_cylinder(f"/beams/{label}", radius=radius, height=2 * half * MM, color=colour,
                                               opacity=0.85),
                    "axis": scene.add_line_segments(f"/axes/{label}", np.zeros((1, 2, 3), np.float32), (30, 30, 30),
                                                    thickness=0.0015),
                    "points": scene.add_point_cloud(f"/points/{label}", np.zeros((1, 3), np.float32), (255, 255, 0),
                                                    point_size=0.002),
                    "label": scene.add_label(f"/labels/{label}", label, font_screen_scale=1.2),
                }
            h["mesh"].position, h["mesh"].wxyz = tuple(mid * MM), _wxyz_z_to(d)
            h["mesh"].radius, h["mesh"].height, h["mesh"].color = radius, 2 * half * MM, colour
            h["axis"].points = (np.array([[mid - 2 * half * d, mid + 2 * half * d]]) * MM).astype(np.float32)
            stripe = [p.points_mm for p in beam.stripes if len(p.points_mm)]
            if stripe:
                h["points"].points = (np.concatenate(stripe) * MM).astype(np.float32)
            h["label"].text = f"{label}  ± {beam.direction_sigma_deg:.3f} deg"
            h["label"].position = tuple((mid + np.array([0.0, -2.2 * radius / MM, 0.0])) * MM)
        for label, h in self._beams.items():
            for handle in h.values():
                handle.visible = label in found
        watching = [v for v in list(self._views.values()) if v.frustum.visible]
        if watching and latest is not None:
            small = latest.frame.image[::4, ::4]
            for view in watching:
                view.frustum.image = np.repeat(small[:, :, None], 3, axis=2)
        plan = self.loop.preview()
        if plan is not self._plan:
            self._show_plan(plan, found)

    def _show_plan(self, plan: Plan | None, found: dict) -> None:
        """The proposal's items, added anew only when the proposal changes."""
        for node in self._plan_nodes:
            node.remove()
        self._plan_nodes, self._plan = [], plan
        if plan is None:
            return
        scene = self.server.scene
        geometry = build(self.calibration, None, plan, {}, self.radius_mm)
        radii = {k: (b.radius_mm or self.radius_mm) for k, b in found.items()}
        for label in sorted({s.beam for s in plan.steps}):
            after = plan.axes_after[label]
            mid = after.midpoint_mm
            half = after.half_span_mm + BEAM_MARGIN_MM
            self._plan_nodes.append(scene.add_cylinder(
                f"/plan/ghosts/{label}", radius=radii.get(label, self.radius_mm) * MM, height=2 * half * MM,
                color=(120, 160, 255), opacity=0.3, position=tuple(mid * MM), wxyz=_wxyz_z_to(unit(after.direction))))
            self._plan_nodes.append(scene.add_label(f"/plan/ghosts/{label}_name", f"{label} after",
                                                    position=tuple((mid + half * unit(after.direction)) * MM)))
        if "target_line" in geometry:
            self._plan_nodes.append(scene.add_mesh_trimesh("/plan/target_line", geometry["target_line"]))
        totals: dict[str, list] = {}  # per beam: degrees, translation, where its path ends
        for i, (step, path) in enumerate(step_paths(plan)):
            lifted = ((path + _lift(step.beam, plan, radii)) * MM).astype(np.float32)
            total = totals.setdefault(step.beam, [0.0, None])
            if step.kind == "rotate":
                segments = np.stack([lifted[:-1], lifted[1:]], axis=1)
                self._plan_nodes.append(scene.add_line_segments(f"/plan/steps/{i}_arc", segments, (255, 60, 200),
                                                                thickness=0.003))
                self._plan_nodes.append(scene.add_arrows(f"/plan/steps/{i}_head", lifted[None, -2:], (255, 60, 200),
                                                         shaft_radius=0.0015, head_radius=0.005, head_length=0.012))
                total[0] += abs(step.angle_deg)
            else:
                self._plan_nodes.append(scene.add_arrows(f"/plan/steps/{i}_move", lifted[None], (255, 140, 0),
                                                         shaft_radius=0.0015, head_radius=0.005, head_length=0.012))
                total[1] = lifted[-1]  # the chained translations end where the beam's middle goes
            total[1] = lifted[-1] if total[1] is None else total[1]
        moves = plan.translations_mm()
        for label, (deg, at) in totals.items():  # one label per moving beam, as Approve says it
            move = moves.get(label, np.zeros(3))
            text = ", ".join(([f"rotate {deg:.2f} deg"] if deg else []) +
                             ([f"move {float(np.linalg.norm(move)):.1f} mm"] if np.any(move) else []))
            self._plan_nodes.append(scene.add_label(f"/plan/steps/{label}_text", f"{label}: {text}", position=tuple(at)))

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            if not self._new.wait(self._period):
                continue
            self._new.clear()
            try:
                self.update()
                self.error = ""
            except Exception as exc:  # the 3-D view must never take the station down; say why
                self.error = f"3-D scene update failed: {exc!r}"
                time.sleep(1.0)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        if self.server is not None:
            self.server.stop()


RELAY_HEADER = "X-Trussalign-Relay"


@contextmanager
def _relay_only(secret: str) -> Iterator[list[bool]]:
    """While a viser server starts: every request to it (handshake or file) without
    ``RELAY_HEADER: secret`` is refused (403) before viser sees it. viser starts its server
    with ``websockets.asyncio.server.serve`` within its constructor; the list yielded says
    whether that happened (else nothing was guarded, and the caller must not go on)."""
    import websockets.asyncio.server as server

    original, applied = server.serve, []

    def serve(handler, *args, process_request=None, **kwargs):
        def check(connection, request):
            if not hmac.compare_digest(request.headers.get(RELAY_HEADER, ""), secret):
                return connection.respond(http.HTTPStatus.FORBIDDEN, "the 3-D view is reached through the station\n")
            return process_request(connection, request) if process_request is not None else None

        applied.append(True)
        return original(handler, *args, process_request=check, **kwargs)

    with _SERVE_PATCH:
        server.serve = serve
        try:
            yield applied
        finally:
            server.serve = original


_SERVE_PATCH = threading.Lock()  # one viser server starting at a time


def _wxyz_of(R: np.ndarray) -> np.ndarray:
    """The quaternion (w, x, y, z) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])
