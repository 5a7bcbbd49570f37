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
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from app.audit import AuditLog
from app.frames import FramePipeline, NoFrame
from app.loop import ApprovalLoop
from app.refusals import Conflict
from hardware.lighting import Lighting
from vision.calibration import Calibration
from vision.calibration.calibrate import CalibrationRefused, calibrate_camera, calibrate_planes
from vision.calibration.quality import coverage_advice, coverage_map, coverage_of
from vision.calibration.sheet import describe_sheet
from vision.calibration.targets import Target
from vision.calibration.verify import verify
from vision.planner import Tolerance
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


MAX_CAPTURES = 120  # about 190 MB of 1280x1024 frames; a calibration needs a few dozen


class BoardHolder(Protocol):
    """Who holds the calibration board up for a capture: on the simulated station, the
    simulated person; on a real station nobody is needed (the operator holds it)."""

    def hold_board(self, plane: str | None, rng: np.random.Generator, *, cols: int, rows: int,
                   square_mm: float) -> None: ...

    def hold_bar(self, rng: np.random.Generator) -> None: ...

    def set_board(self, board) -> None: ...


class CalibrationSession:
    """The guided calibration's captures, kept in memory until computed and saved.

    Args:
        frames: The frame pipeline (captures are its next fresh frames).
        loop: The approval loop, suspended during each capture.
        lighting: The projectors (held during each capture, frames labelled by what was lit).
        audit: The audit log.
        calibration: The calibration in force (its light planes are calibrated anew).
        projectors_enabled: The projectors lit in normal operation (restored after a capture).
        data_dir: Where ``save`` writes ``calibration.json``.
        board_holder: Puts the board in view for each capture (the simulation), or None.
    """

    name = "calibration"
    cols, rows, square_mm = 9, 6, 30.0
    target = Target("checkerboard", cols, rows, square_mm)

    def __init__(self, *, frames: FramePipeline, loop: ApprovalLoop, lighting: Lighting, audit: AuditLog,
                 calibration: Calibration, projectors_enabled: list[str], data_dir: Path,
                 board_holder: BoardHolder | None = None):
        self.frames, self.loop, self.lighting, self.audit = frames, loop, lighting, audit
        self.planes = calibration.planes
        self.in_force = calibration
        self.projectors_enabled = list(projectors_enabled)
        self.data_dir = Path(data_dir)
        self.board_holder = board_holder
        self.captures: dict[int, Capture] = {}
        self.result: dict | None = None
        self.calibration: Calibration | None = None
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(0)

    def start(self) -> None:
        pass

    def stop(self) -> None:
        self.clear()

    def _frame(self, lit: frozenset[str]) -> np.ndarray:
        """The next frame exposed after now with exactly ``lit`` lit (switched first)."""
        self.lighting.set(lit)
        try:
            return self.frames.fresh(time.monotonic(), lit=lit).frame.image
        except NoFrame as exc:
            raise Conflict(str(exc)) from None

    def capture(self, kind: str, plane: str | None, who: str) -> dict:
        """Capture one view (``camera``) or one lit/dark pair for a light plane (``plane``).

        Raises:
            Conflict: ``MAX_CAPTURES`` are kept already (compute, save or clear first).
        """
        if len(self.captures) >= MAX_CAPTURES:
            raise Conflict(f"{MAX_CAPTURES} captures are kept already: compute and save, or clear, first")
        names = [p.name for p in self.planes]
        if kind == "plane" and plane not in names:
            raise CalibrationRefused(f"plane: expected one of {', '.join(names)}, got {plane!r}")
        if kind not in ("camera", "plane", "bar"):
            raise CalibrationRefused(f"kind: expected camera, plane or bar, got {kind!r}")
        enabled = set(self.projectors_enabled)
        with self._lock, self.loop.suspended("calibration capture", who), self.lighting.hold("calibration"):
            try:
                if self.board_holder is not None and kind == "bar":
                    self.board_holder.hold_bar(self._rng)
                elif self.board_holder is not None:
                    self.board_holder.hold_board(plane if kind == "plane" else None, self._rng, cols=self.cols,
                                                 rows=self.rows, square_mm=self.square_mm)
                # A bar is seen by every plane at once; a plane's view by its own alone.
                image = self._frame(frozenset(names) if kind == "bar" else
                                    frozenset([plane]) if kind == "plane" else frozenset())
                dark = self._frame(frozenset()) if kind == "plane" else None
            finally:
                self.lighting.set(frozenset(enabled))
                if self.board_holder is not None:
                    self.board_holder.set_board(None)
        seen = None if kind == "bar" else self.target.find(dark if dark is not None else image)
        corners = None if seen is None else seen[1]
        stripe = None
        if kind == "bar":
            stripes = detect_stripes(image, None)
            stripe = np.concatenate([s.centre_px for s in stripes]) if stripes else None
        elif dark is not None:
            stripes = detect_stripes(image, dark)
            stripe = np.concatenate([s.centre_px for s in stripes]) if stripes else None
        cap = Capture(next(self._ids), kind, plane, image, dark, corners, stripe)
        self.captures[cap.id] = cap
        info = cap.summary()
        self.audit.record("calibration", who=who, phase="capture", capture=info["id"], view=info["kind"],
                                  plane=plane, corners=info["corners"], stripe_points=info["stripe_points"])
        return cap.summary()

    def coverage(self) -> dict:
        """Where the captures' target points fell in the image (live, before computing):
        per cell of the coverage grid, how many; and the image zones no capture reached."""
        caps = [c for c in self.captures.values() if c.corners is not None]
        h, w = caps[0].image.shape[:2] if caps else (1, 1)
        cov = coverage_of(w, h, [c.corners for c in caps])
        return {**cov, "empty_zones": coverage_advice(cov), "map": coverage_map(cov)}

    def compute_inputs(self) -> tuple:
        """What ``calibrate_captures`` needs, as plain data (for the worker process): the
        camera views, each plane's views, the target and the tolerances in force.

        Raises:
            CalibrationRefused: no camera view captured.
        """
        if not any(c.kind == "camera" for c in self.captures.values()):
            raise CalibrationRefused("no camera view captured yet: views of the board (15 or more advised) and each "
                                     "plane's poses (3 or more) are needed first")
        cams = [(f"capture {c.id}", c.image) for c in self.captures.values() if c.kind == "camera"]
        plane_views = [(p.name, p.beam, [(f"capture {c.id}", c.image, c.dark) for c in self.captures.values()
                                         if c.kind == "plane" and c.plane == p.name]) for p in self.planes]
        return cams, plane_views, self.target, self.loop.settings.alignment.tolerance

    def computed(self, calibration: Calibration, result: dict) -> dict:
        """Keep a computed calibration (ready to save) and its figures."""
        self.calibration, self.result = calibration, result
        return result

    def check_inputs(self) -> tuple:
        """What ``check_with_bar`` needs: the calibration in force and the bar captures.

        Raises:
            CalibrationRefused: no bar captured.
        """
        bars = [(f"capture {c.id}", c.image, None) for c in self.captures.values() if c.kind == "bar"]
        if not bars:
            raise CalibrationRefused("no bar captured: lay a straight bar across every light plane and capture "
                                     "three poses or more")
        return self.in_force, bars

    def save(self, who: str) -> str:
        if self.calibration is None:
            raise Conflict("nothing to save: compute first")
        path = self.data_dir / "calibration.json"
        self.calibration.save(path)
        self.audit.record("calibration", who=who, phase="saved", path=str(path))
        return str(path)

    def clear(self) -> None:
        self.captures.clear()
        self.result, self.calibration = None, None


def calibrate_captures(cams: list[tuple[str, np.ndarray]], plane_views: list, target: Target,
                       tolerance: Tolerance) -> tuple[Calibration, dict]:
    """Calibrate from captures (the camera from its views, then camera, poses and planes
    together), judged against ``tolerance``; the calibration and the figures the page shows.
    Plain data in and out: it runs in the worker process for heavy requests."""
    cam = calibrate_camera(cams, target=target)
    pc = calibrate_planes(cam.camera, plane_views, target=target, camera_views=cam.refinement.views,
                          tolerance=tolerance)
    K = pc.calibration.camera.matrix
    ref = pc.refinement
    sd = dict(zip(ref.parameter_names, np.sqrt(np.diag(ref.covariance)).tolist()))
    return pc.calibration, {
        "camera": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                   "distortion": pc.calibration.camera.distortion.tolist(), "rms_px": ref.target_rms_px,
                   "sigma": {k: sd[k] for k in ("fx", "fy", "cx", "cy")},
                   "per_view_px": ref.view_rms, "dropped": ref.dropped,
                   "without_board": cam.views_without_target, "distortion_model": ref.model_note},
        "planes": [{"plane": f.plane.name, "poses": f.poses, "rms_mm": pc.quality["planes"][f.plane.name]["rms_mm"],
                    "inliers": f.inliers, "points": f.points, "sheet_mm": f.plane.sheet_mm,
                    "sheet_sigma_mm": f.plane.sheet_sigma_mm, "sheet": describe_sheet(f.plane)} for f in pc.planes],
        "predicted": pc.quality["predicted"], "warnings": pc.warnings, "good_enough": pc.good_enough,
        "tolerance": {"angle_deg": tolerance.angle_deg, "offset_mm": tolerance.offset_mm},
        "counts": {"camera_views": len(cams), "plane_poses": {f.plane.name: f.poses for f in pc.planes},
                   "poses_needed": pc.quality.get("poses_needed")},
        "coverage": {**pc.quality["coverage"], "map": coverage_map(pc.quality["coverage"])}}


def check_with_bar(calibration: Calibration, bars: list, radius_mm: float | None) -> dict:
    """The calibration checked with a straight bar across every plane (``vision.calibration.verify``),
    on the bar captures; its figures per pose and the summary. Runs in the worker process.

    Raises:
        CalibrationRefused: the captures cannot be checked (the reason).
    """
    try:
        report = verify(calibration, bars, radius_mm=radius_mm)
    except ValueError as exc:
        raise CalibrationRefused(str(exc)) from None
    poses = [{"capture": p.name, "found": p.found, "reason": p.reason, "angle_deg": p.angle_deg,
              "offset_mm": p.offset_mm, "angle_sigma_deg": p.angle_sigma_deg,
              "offset_sigma_mm": p.offset_sigma_mm, "radius_error_mm": p.radius_error_mm, "failed": list(p.failed)}
             for p in report.poses]
    return {"summary": report.summary(), "poses": poses}
