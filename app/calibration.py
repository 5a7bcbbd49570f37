"""The guided calibration on the live camera (the dashboard's calibration page).

Captures are kept in memory until computed and saved: camera views (projectors off) and,
per light plane, lit/dark pairs (only that projector on, then all off). On the simulated
station each capture first puts the simulated checkerboard at a new pose, so the whole
procedure can be seen without hardware.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vision.calibrate import CalibrationRefused, calibrate_camera, calibrate_plane, find_board
from vision.calibration import Calibration
from vision.rigs import camera_board, plane_board
from vision.stripes import detect_stripes


@dataclass
class Capture:
    id: int
    kind: str  # "camera" or "plane"
    plane: str | None
    image: np.ndarray
    dark: np.ndarray | None
    corners: np.ndarray | None
    stripe_px: np.ndarray | None

    def summary(self) -> dict:
        return {"id": self.id, "kind": self.kind, "plane": self.plane,
                "corners": 0 if self.corners is None else len(self.corners),
                "stripe_points": 0 if self.stripe_px is None else len(self.stripe_px)}

    def preview_jpeg(self) -> bytes:
        out = cv2.cvtColor(self.image if self.dark is None else self.dark, cv2.COLOR_GRAY2BGR)
        if self.stripe_px is not None:
            for x, y in self.stripe_px[::2]:
                cv2.circle(out, (int(round(x)), int(round(y))), 1, (0, 0, 255), -1)
        if self.corners is not None:
            for x, y in self.corners:
                cv2.drawMarker(out, (int(round(x)), int(round(y))), (0, 255, 0), cv2.MARKER_CROSS, 9, 1)
        return cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()


@dataclass
class CalibrationSession:
    station: object
    cols: int = 9
    rows: int = 6
    square_mm: float = 30.0
    captures: dict[int, Capture] = field(default_factory=dict)
    result: dict | None = None
    calibration: Calibration | None = None

    def __post_init__(self) -> None:
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(0)

    def _frame(self) -> np.ndarray:
        return self.station.fresh_frame(time.time()).frame.image

    def _sim_board(self, plane: str | None) -> None:
        """On the simulated station, put the simulated board at a new pose."""
        sim = self.station.sim
        if sim is None:
            return
        spec = dict(cols=self.cols, rows=self.rows, square_mm=self.square_mm)
        cam = sim.rig.camera
        for _ in range(50):  # as a person would: hold the board where the camera sees all of it
            if plane is None:
                board = camera_board(sim.rig, self._rng, min_tilt_deg=25, max_tilt_deg=55, **spec)
            else:
                board = plane_board(sim.rig, [p.name for p in sim.rig.projectors].index(plane), self._rng, **spec)
            w, h = (board.cols + 1) * board.square_mm, (board.rows + 1) * board.square_mm
            outline = board.t + np.array([[x, y, 0.0] for x in (-20, w + 20) for y in (-20, h + 20)]) @ board.R.T
            uv = cam.project(outline)
            if np.all((uv > 10) & (uv < np.array([cam.width - 10, cam.height - 10]))):
                break
        sim.set_board(board)

    def capture(self, kind: str, plane: str | None, who: str) -> dict:
        """Capture one view (``camera``) or one lit/dark pair for a light plane (``plane``)."""
        link = self.station.link
        names = [p.name for p in self.station.calibration.planes]
        if kind == "plane" and plane not in names:
            raise CalibrationRefused(f"plane: expected one of {', '.join(names)}, got {plane!r}")
        if kind not in ("camera", "plane"):
            raise CalibrationRefused(f"kind: expected camera or plane, got {kind!r}")
        enabled = set(self.station.config.projectors.enabled)
        with self._lock, self.station.busy("calibration capture", who):
            try:
                self._sim_board(plane if kind == "plane" else None)
                for name in names:
                    link.set_projector(name, kind == "plane" and name == plane)
                image = self._frame()
                dark = None
                if kind == "plane":
                    link.set_projector(plane, False)
                    dark = self._frame()
            finally:
                for name in names:
                    link.set_projector(name, name in enabled)
                if self.station.sim is not None:
                    self.station.sim.set_board(None)
        corners = find_board(dark if dark is not None else image, self.cols, self.rows)
        stripe = None
        if dark is not None:
            stripes = detect_stripes(image, dark)
            stripe = np.concatenate([s.centre_px for s in stripes]) if stripes else None
        cap = Capture(next(self._ids), kind, plane, image, dark, corners, stripe)
        self.captures[cap.id] = cap
        info = cap.summary()
        self.station.audit.record("calibration", who=who, phase="capture", capture=info["id"], view=info["kind"],
                                  plane=plane, corners=info["corners"], stripe_points=info["stripe_points"])
        return cap.summary()

    def compute(self) -> dict:
        """Calibrate from the captures; the figures, and a calibration ready to save."""
        cams = [(f"capture {c.id}", c.image) for c in self.captures.values() if c.kind == "camera"]
        # The planes' boards (their dark frames) join the camera views: they constrain the
        # camera where the beams are measured (README, Calibration).
        cams += [(f"capture {c.id} (plane {c.plane})", c.dark) for c in self.captures.values()
                 if c.kind == "plane" and c.corners is not None]
        cam = calibrate_camera(cams, cols=self.cols, rows=self.rows, square_mm=self.square_mm)
        planes, figures = [], []
        for p in self.station.calibration.planes:
            views = [(f"capture {c.id}", c.image, c.dark) for c in self.captures.values()
                     if c.kind == "plane" and c.plane == p.name]
            pc = calibrate_plane(cam.camera, views, name=p.name, cylinder=p.cylinder, cols=self.cols,
                                 rows=self.rows, square_mm=self.square_mm)
            planes.append(pc.plane)
            figures.append({"plane": p.name, "poses": pc.poses, "rms_mm": pc.rms_mm, "inliers": pc.inliers,
                            "points": pc.points})
        self.calibration = Calibration(cam.camera, tuple(planes))
        K = cam.camera.matrix
        self.result = {"camera": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                                  "distortion": cam.camera.distortion.tolist(), "rms_px": cam.rms_px, "sigma": cam.sigma,
                                  "per_view_px": dict(zip(cam.views_used, cam.per_view_px)),
                                  "suspects": cam.suspects, "without_board": cam.views_without_board},
                       "planes": figures}
        return self.result

    def save(self, who: str) -> str:
        if self.calibration is None:
            raise CalibrationRefused("nothing to save: compute first")
        path = Path(self.station.data_dir) / "calibration.json"
        self.calibration.save(path)
        self.station.audit.record("calibration", who=who, phase="saved", path=str(path))
        return str(path)

    def clear(self) -> None:
        self.captures.clear()
        self.result, self.calibration = None, None
