"""The annotated image previews a proposal: each moving beam drawn where the plan leaves
it, found where independent kinematics (OpenCV's Rodrigues) and projection put it."""

import math

import cv2
import numpy as np

from app.annotate import annotate
from vision.geometry import Axis, unit
from vision.measure import Pipeline
from vision.planner import plan


def _moved(points, direction, steps):
    for s in steps:
        if s["kind"] == "rotate":
            R, _ = cv2.Rodrigues(np.asarray(s["axis_direction"]) * math.radians(s["angle_deg"]))
            p0 = np.asarray(s["axis_point"])
            points, direction = (points - p0) @ R.T + p0, R @ direction
        else:
            points = points + np.asarray(s["vector_mm"])
    return points, direction


def _limbs_px(camera, points, direction, radius, n=24):
    """Pixels of a cylinder's two silhouette lines along its measured length."""
    mid = 0.5 * (points[0] + points[-1])
    half = 0.5 * float(np.linalg.norm(points[-1] - points[0]))
    c = mid + np.linspace(-half, half, n)[:, None] * direction
    side = np.cross(direction, c)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    limbs = np.concatenate([c + radius * side, c - radius * side])
    uv, _ = cv2.projectPoints(limbs, np.zeros(3), np.zeros(3), camera.matrix, camera.distortion)
    return uv.reshape(-1, 2)


def _near(mask, uv, r=2):
    return np.array([mask[int(v) - r:int(v) + r + 1, int(u) - r:int(u) + r + 1].any() for u, v in np.rint(uv)])


def test_the_proposal_is_drawn_where_the_moving_beam_will_be(station, station_frame):
    image, _ = station_frame
    m = Pipeline(station.calibration, radius_mm=25.0).measure(image)
    axes = {b.label: Axis(b.label, np.asarray(b.axis_points_mm), unit(b.direction)) for b in m.beams}
    p = plan(axes, mode="hold", hold="K")
    assert {s["cylinder"] for s in p.to_json()["steps"]} == {"L"}
    plain = annotate(image, m, station.camera)
    shown = annotate(image, m, station.camera, plan=p)
    changed = np.abs(shown.astype(int) - plain.astype(int)).max(axis=2) > 40
    points, direction = _moved(axes["L"].points_mm, axes["L"].direction, p.to_json()["steps"])
    radius = m.beam("L").radius_mm
    # Dashed: about half of the silhouette's length is drawn, within 2 px of where it projects.
    assert _near(changed, _limbs_px(station.camera, points, direction, radius)).mean() >= 0.35
    # The translation's arrow ends at the beam's middle where it will be.
    tip, _ = cv2.projectPoints(0.5 * (points[0] + points[-1])[None], np.zeros(3), np.zeros(3),
                               station.camera.matrix, station.camera.distortion)
    assert _near(changed, tip.reshape(-1, 2), r=3).all()
    # The held beam does not move: nothing is drawn along it.
    k = axes["K"]
    assert not _near(changed, _limbs_px(station.camera, k.points_mm, k.direction, m.beam("K").radius_mm)).any()
