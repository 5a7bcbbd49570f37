"""The 3-D scene engineers inspect: one geometry, shown live in viser and exported as GLB.

Camera frame, metres. Camera frustum (viser, with the live image), the light planes
(translucent), the triangulated stripe points, the fitted beams as meshes coloured by
their direction uncertainty (green 0 to red 0.05 deg), each axis as a line, the target
alignment line, the proposal's rotations (arc arrows about G) and translations (arrows),
a ghost of each beam where the proposal will put it, and each arm's base frame.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import trimesh

from app.frames import FramePipeline, MeasuredFrame
from app.loop import ApprovalLoop
from vision.calibration import Calibration
from vision.geometry import Transform, perpendicular_basis, rotation_about, unit
from vision.measure import Measurement
from vision.planner import Plan

MM = 1e-3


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
        quad.visual.face_colors = [255, 60, 60, 60]
        out[f"planes/{plane.name}"] = quad
    for label, beam in beams.items():
        pts = np.asarray(beam.axis_points_mm)
        d = unit(np.asarray(beam.direction))
        mid = pts.mean(axis=0)
        half = 0.5 * float(np.linalg.norm(pts[-1] - pts[0])) + 60.0
        a, b = (mid - half * d) * MM, (mid + half * d) * MM
        colour = _uncertainty_colour(beam.direction_sigma_deg, 200)
        out[f"beams/{label}"] = _cylinder(a, b, (beam.radius_mm or radius_mm) * MM, colour, 32)
        out[f"axes/{label}"] = _cylinder((mid - 2 * half * d) * MM, (mid + 2 * half * d) * MM, 0.0012, [30, 30, 30, 255], 8)
        stripe_pts = [p.points_mm for p in beam.stripes if len(p.points_mm)]
        if stripe_pts:
            cloud = trimesh.PointCloud(np.concatenate(stripe_pts) * MM, colors=[255, 255, 0, 255])
            out[f"points/{label}"] = cloud
    if plan is not None and beams:
        axes_after = plan.axes_after
        for label, ax in axes_after.items():
            pts = ax.points_mm
            mid, d = pts.mean(axis=0), unit(ax.direction)
            half = 0.5 * float(np.linalg.norm(pts[-1] - pts[0])) + 60.0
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
        for i, step in enumerate(plan.steps):
            if step.kind == "rotate":
                out[f"steps/{i}_rotate_{step.beam}"] = _arc_arrow(step.axis_point_mm, step.axis_direction,
                                                                      step.angle_deg, radius_mm * 2.2)
            else:
                start = beams[step.beam].axis_points_mm if step.beam in beams else None
                origin = np.asarray(start).mean(axis=0) if start is not None else np.zeros(3)
                out[f"steps/{i}_translate_{step.beam}"] = _arrow(origin * MM, (origin + step.vector_mm) * MM,
                                                                     0.0015, [255, 140, 0, 255])
    for label, T_cb in T_cam_base.items():
        frame = trimesh.creation.axis(origin_size=0.006, axis_length=0.08)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = T_cb.R, T_cb.t * MM
        frame.apply_transform(T)
        out[f"bases/{label}"] = frame
    return out


def _arc_arrow(centre_mm: np.ndarray, axis: np.ndarray, angle_deg: float, radius_mm: float) -> trimesh.Trimesh:
    """An arc about the rotation axis G, swept by the step's angle (at least 30 deg to be seen)."""
    e1, e2 = perpendicular_basis(unit(axis))
    sweep = math.radians(max(30.0, abs(angle_deg))) * (1 if angle_deg >= 0 else -1)
    ts = np.linspace(0, sweep, 24)
    pts = [centre_mm + radius_mm * (math.cos(t) * e1 + math.sin(t) * e2) for t in ts]
    parts = [_cylinder(pts[i] * MM, pts[i + 1] * MM, 0.0015, [255, 60, 200, 255], 8) for i in range(len(pts) - 2)]
    parts.append(_arrow(pts[-2] * MM, pts[-1] * MM + (pts[-1] - pts[-2]) * MM * 2, 0.0015, [255, 60, 200, 255]))
    return trimesh.util.concatenate(parts)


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

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass


class LiveScene(StationScene):
    """The same scene in viser, beside FastAPI on its own port, refreshed with the frames
    (at most ``rate_hz``), in a thread of its own."""

    name = "viser"

    def __init__(self, *, host: str, port: int, rate_hz: float = 4.0, **kwargs):
        super().__init__(**kwargs)
        self.host, self.port = host, port
        self.server = None
        self._period = 1.0 / rate_hz
        self._stop = threading.Event()
        self._new = threading.Event()
        self._names: set[str] = set()
        self._thread = threading.Thread(target=self._run, name="viser-scene", daemon=True)
        self.frames.subscribe(self.on_frame)

    def on_frame(self, measured: MeasuredFrame) -> None:
        self._new.set()

    def start(self) -> None:
        import viser

        # Loopback only: the page reaches it through the authenticated relay (/api/v1/viser/ws).
        self.server = viser.ViserServer(host="127.0.0.1", port=self.port, verbose=False)
        self.server.gui.configure_theme(show_share_button=False)
        # Its share button's request would open a public tunnel: refused, whoever sends it.
        self.server.request_share_url = lambda verbose=True: None
        self.server.scene.set_up_direction("-y")
        # Start behind and above the camera, looking at the beams (camera frame, metres).
        self.server.initial_camera.up = (0.0, -1.0, 0.0)
        self.server.initial_camera.position = (0.0, -0.45, -0.35)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.52)
        self._thread.start()

    def _run(self) -> None:
        cam = self.calibration.camera
        fov = 2 * math.atan(cam.height / 2 / cam.matrix[1, 1])
        while not self._stop.wait(self._period):
            if not self._new.wait(self._period):
                continue
            self._new.clear()
            try:
                geometry = self.geometry()
                latest = self.frames.latest
                if latest is not None:
                    small = latest.frame.image[::4, ::4]
                    self.server.scene.add_camera_frustum(
                        "/camera", fov=fov, aspect=cam.width / cam.height, scale=0.08,
                        image=np.repeat(small[:, :, None], 3, axis=2))
                names = set()
                for name, geom in geometry.items():
                    key = "/" + name
                    names.add(key)
                    if isinstance(geom, trimesh.PointCloud):
                        self.server.scene.add_point_cloud(key, points=np.asarray(geom.vertices, dtype=np.float32),
                                                          colors=(255, 255, 0), point_size=0.002)
                    else:
                        self.server.scene.add_mesh_trimesh(key, geom)
                for gone in self._names - names:
                    self.server.scene.remove_by_name(gone)
                self._names = names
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
