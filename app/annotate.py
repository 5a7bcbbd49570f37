"""The annotated frame the operator sees: stripes, their sub-pixel centre lines, the 1988
corner construction (as in the thesis' Plate 5), axis points, the fitted beams' outlines
projected back into the image, and labels. A beam the measurement rejected is drawn in
its own colour with why (its stripes, and the cylinder that was fitted to them), so that
an operator sees a dirty beam or a tube behind it, not a station that does not work.

With a plan (the open proposal, or the move being made), each moving beam is drawn where
the plan leaves it (a dashed outline, "L after"), with the way there: the arc its end
sweeps in each rotation (its sense) and an arrow per translation, chained."""

from __future__ import annotations

import cv2
import numpy as np

from vision.calibration import Camera
from vision.geometry import unit
from vision.results import Measurement, short_reason
from vision.planner import Plan, in_camera_words, step_paths

_SHIFT = 4  # sub-pixel drawing: coordinates times 16
_BEAM_COLOURS = [(0, 165, 255), (255, 200, 0), (120, 255, 120), (255, 120, 255)]  # BGR
_UNASSIGNED = (110, 110, 110)
_CORNER = (0, 255, 255)
_CENTRE = (0, 0, 255)
_AXIS_POINT = (255, 0, 255)
_REJECTED = (60, 60, 255)
BEAM_MARGIN_MM = 40.0  # a beam's outline reaches this far past its outer light planes


def _pts(px: np.ndarray) -> np.ndarray:
    return np.rint(np.asarray(px) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def beam_outline_px(camera: Camera, point_mm: np.ndarray, direction: np.ndarray, radius_mm: float,
                    half_length_mm: float, samples: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two limbs and the axis of a cylinder as seen by the camera, in distorted pixels.

    For a sample ``c`` on the axis, the silhouette lies at ``c +/- r * unit(d x c)`` (the
    limb points seen from the camera centre at the origin).
    """
    d = unit(direction)
    s = np.linspace(-half_length_mm, half_length_mm, samples)
    c = point_mm + s[:, None] * d
    side = np.cross(d, c)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    return camera.project(c + radius_mm * side), camera.project(c - radius_mm * side), camera.project(c)


def _draw_lines(out: np.ndarray, lines, colour) -> None:
    """Polylines in distorted pixels, sub-pixel and anti-aliased; a line with a point the
    lens model could not place (behind the camera) is left out."""
    for line in lines:
        if np.isfinite(line).all():
            cv2.polylines(out, [_pts(line)], False, colour, 1, cv2.LINE_AA, _SHIFT)


def _draw_dashed(out: np.ndarray, line: np.ndarray, colour) -> None:
    """A polyline drawn as dashes: every other one of its segments."""
    if not np.isfinite(line).all():
        return
    for k in range(0, len(line) - 1, 2):
        cv2.line(out, tuple(_pts(line[k])[0, 0]), tuple(_pts(line[k + 1])[0, 0]), colour, 2, cv2.LINE_AA, _SHIFT)


def _arrow(out: np.ndarray, path_px: np.ndarray, colour, scale: float) -> None:
    """A polyline with an arrowhead at its end (a fixed size in pixels)."""
    if len(path_px) < 2 or not np.isfinite(path_px).all():
        return
    cv2.polylines(out, [_pts(path_px)], False, colour, 2, cv2.LINE_AA, _SHIFT)
    tip, tail = path_px[-1], path_px[-2]
    n = float(np.linalg.norm(tip - tail))
    if n < 1e-6:
        return
    back = (tail - tip) / n * 9 * scale
    for sign in (1, -1):
        c, s = np.cos(sign * 0.45), np.sin(sign * 0.45)
        wing = tip + np.array([c * back[0] - s * back[1], s * back[0] + c * back[1]])
        cv2.line(out, tuple(_pts(tip)[0, 0]), tuple(_pts(wing)[0, 0]), colour, 2, cv2.LINE_AA, _SHIFT)


def _draw_plan(out: np.ndarray, plan: Plan, camera: Camera, radii: dict[str, float], colours: dict[str, tuple],
               scale: float) -> None:
    ends: dict[str, np.ndarray] = {}
    for step, path in step_paths(plan):
        px = camera.project(path)
        _arrow(out, px, colours.get(step.beam, (255, 255, 255)), scale)
        if step.kind == "translate" and np.isfinite(px[-1]).all():
            ends[step.beam] = px[-1]
    # Each translation in words at its arrow's tip: one along the camera's view is a short
    # arrow in the image, and its words say how far and which way.
    for label, v in plan.translations_mm().items():
        if label in ends:
            x, y = ends[label]
            cv2.putText(out, f"{label}: {in_camera_words(v)}", (int(x) + 8, int(y) - int(8 * scale)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, colours.get(label, (255, 255, 255)), 1, cv2.LINE_AA)
    for label in sorted({s.beam for s in plan.steps}):
        before, after = plan.axes_before[label], plan.axes_after[label]
        half = before.half_span_mm + BEAM_MARGIN_MM
        left, right, _ = beam_outline_px(camera, after.midpoint_mm, after.direction, radii.get(label, 25.0), half)
        colour = colours.get(label, (255, 255, 255))
        _draw_dashed(out, left, colour)
        _draw_dashed(out, right, colour)
        if np.isfinite(right[-1]).all():
            x, y = right[-1]
            cv2.putText(out, f"{label} after", (int(x) + 6, int(y) + int(16 * scale)), cv2.FONT_HERSHEY_SIMPLEX,
                        0.55 * scale, colour, 1, cv2.LINE_AA)


def annotate(image: np.ndarray, measurement: Measurement, camera: Camera, *,
             misalignment: dict[str, float] | None = None, frame_id: int | None = None,
             plan: Plan | None = None) -> np.ndarray:
    """Draw the measurement onto a copy of the frame.

    Args:
        image: (H, W) uint8 frame.
        measurement: What the pipeline found in it.
        camera: The calibration's camera (to project 3-D results back into the image).
        plan: The move to preview: each moving beam where it will end up and the way there.

    Returns:
        (H, W, 3) uint8 BGR image.
    """
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    assigned = {id(p.stripe) for b in measurement.beams for p in b.stripes}
    for stripe in measurement.stripes:
        if id(stripe) not in assigned:
            cv2.polylines(out, [_pts(stripe.centre_px)], False, _UNASSIGNED, 1, cv2.LINE_AA, _SHIFT)
    scale = max(1.0, image.shape[1] / 640)
    lines = []
    for k, beam in enumerate(measurement.beams):
        colour = _BEAM_COLOURS[k % len(_BEAM_COLOURS)] if beam.found else _REJECTED
        if not beam.found:
            lines.append((f"{beam.label} not found: {short_reason(beam.reason or '')}", _REJECTED))
        for part in beam.stripes:
            if len(part.centre_px) == 0:
                continue
            cv2.polylines(out, [_pts(part.centre_px)], False, colour, 1, cv2.LINE_AA, _SHIFT)
            if part.corners is not None:
                for c in part.corners.corners_px:
                    x, y = np.rint(c).astype(int)
                    cv2.rectangle(out, (x - 2, y - 2), (x + 2, y + 2), _CORNER, 1)
                x, y = np.rint(part.corners.centre_px).astype(int)
                cv2.drawMarker(out, (x, y), _CENTRE, cv2.MARKER_CROSS, int(8 * scale), 1)
            top = part.centre_px[np.argmin(part.centre_px[:, 1])]
            cv2.putText(out, part.plane.name, (int(top[0]) + 4, int(top[1]) - 6), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4 * scale, colour, 1, cv2.LINE_AA)
        if not beam.found:
            if beam.fit is not None and beam.stripes:
                # The cylinder that was fitted and rejected, over its stripes.
                pts = np.array([p.points_mm.mean(axis=0) for p in beam.stripes])
                mid = beam.fit.point_mm + ((pts.mean(axis=0) - beam.fit.point_mm) @ beam.fit.direction) * beam.fit.direction
                half = 0.5 * float(np.ptp((pts - mid) @ beam.fit.direction)) + BEAM_MARGIN_MM
                _draw_lines(out, beam_outline_px(camera, mid, beam.fit.direction, beam.fit.radius_mm, half)[:2], colour)
            if beam.stripes and len(beam.stripes[0].centre_px):
                x, y = beam.stripes[0].centre_px[np.argmax(beam.stripes[0].centre_px[:, 1])]
                cv2.putText(out, f"{beam.label}? {short_reason(beam.reason or '')}", (int(x) - 20, int(y) + int(18 * scale)),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, colour, 1, cv2.LINE_AA)
            continue
        pts = np.asarray(beam.axis_points_mm)
        mid = pts.mean(axis=0)
        half = beam.axis().half_span_mm + BEAM_MARGIN_MM
        left, right, axis = beam_outline_px(camera, mid, beam.direction, beam.radius_mm, half)
        _draw_lines(out, (left, right, axis), colour)
        for p in camera.project(pts):
            cv2.circle(out, tuple(np.rint(p * (1 << _SHIFT)).astype(int)), int(4 * scale) << _SHIFT,
                       _AXIS_POINT, -1, cv2.LINE_AA, _SHIFT)
        x, y = left[0]
        cv2.putText(out, beam.label, (int(x), int(y) - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.8 * scale, colour, 2,
                    cv2.LINE_AA)
    if plan is not None:
        colours = {b.label: _BEAM_COLOURS[k % len(_BEAM_COLOURS)] for k, b in enumerate(measurement.beams)}
        radii = {b.label: b.radius_mm for b in measurement.beams if b.found}
        _draw_plan(out, plan, camera, radii, colours, scale)
    head = []
    if frame_id is not None:
        head.append((f"frame {frame_id}", (255, 255, 255)))
    if misalignment is not None:
        head.append((f"this frame: {misalignment['angle_deg']:.3f} deg  {misalignment['offset_mm']:.2f} mm", (255, 255, 255)))
    for i, (text, colour) in enumerate(head + lines):
        cv2.putText(out, text, (10, int(24 * scale * (i + 1))), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale,
                    colour, 1, cv2.LINE_AA)
    return out
