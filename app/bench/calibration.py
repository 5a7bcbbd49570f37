"""``trussalign bench --calibration-check``: the procedure a user follows (``calibrate
camera``, then ``calibrate planes``), on rendered views of rigs with known truth.

Per draw (a seed: board poses, noise and station frames) and rig: the camera from about 20
views, then the planes with the first 8 and with all 12 board poses per plane (with dark
views; and with the lit views alone at 8 poses, to measure what a missing dark view
costs). Figures: the pixel map's error after the best turn of the camera frame (where the
stripes fall), the worst plane's angle and offset at the beams (turned back), and what the
station acts on: the misalignment (angle, offset) measured on the same station frames
with the recovered calibration against the true one (frame-invariant), with the
calibration's predicted sigma of it and whether the error falls within 2 sigma. The
circle-grid rig runs the whole procedure on an asymmetric circle grid, a red laser seen
by a colour camera and JPEG files (read back through the CLI's decoder, red channel).
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np

from vision.calibration.calibrate import calibrate_camera, calibrate_planes, frame_turn, plane_error, stripe_pixels
from vision.geometry import Axis
from vision.images import decode_image
from vision.measure import Pipeline
from vision.planner import misalignment
from vision.rigs import camera_calibration_views, plane_calibration_views, station_rig, wide_rig
from vision.calibration.targets import Target

CAMERA_VIEWS = 20
POSES = (8, 12)
TARGETS = {"mis_angle": 0.03, "mis_offset": 0.2, "pixel": 0.5, "plane_deg": 0.05, "plane_mm": 0.15}
COVERAGE_TARGET = 0.9
CHECKER = Target("checkerboard", 9, 6, 30.0)
CIRCLES = Target("asymmetric", 4, 11, 20.0)  # OpenCV's own asymmetric pattern's layout, 20 mm rows
CIRCLE_RADIUS_MM = 6.0
FRAMES = 6  # station frames per draw (plain and with a dark frame)


def _colour_jpeg(lit: np.ndarray, dark: np.ndarray | None, quality: int = 90) -> tuple[np.ndarray, np.ndarray | None]:
    """A red laser on a colour camera, stored as JPEG and read back on its red channel:
    the scene (the dark view) in all three channels, the laser's light in red alone."""
    out = []
    for img in (lit, dark):
        if img is None:
            out.append(None)
            continue
        base = dark if dark is not None else img
        bgr = np.dstack([base, base, img])
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        out.append(decode_image(data.tobytes(), "view.jpg", channel="red"))
    return out[0], out[1]


def _draw(rig_name: str, seed: int) -> list[dict]:
    """One draw on one rig: the rows of its figures (one per plane-pose count and variant)."""
    rig = {"station": station_rig, "wide": wide_rig, "circles": station_rig}[rig_name]()
    truth = rig.calibration
    rng = np.random.default_rng(seed)
    circles = rig_name == "circles"
    target = CIRCLES if circles else CHECKER
    board = dict(cols=target.cols, rows=target.rows, square_mm=target.spacing_mm)
    if circles:
        board.update(circles="asymmetric", circle_radius_mm=CIRCLE_RADIUS_MM)
    camera_views = camera_calibration_views(rig, rng, CAMERA_VIEWS, min_tilt_deg=25.0, max_tilt_deg=60.0, **board)
    plane_views = [plane_calibration_views(rig, i, rng, max(POSES), **board) for i in range(len(truth.planes))]
    if circles:
        camera_views = [(n, _colour_jpeg(img, img)[0]) for n, img in camera_views]
        plane_views = [[(n, *_colour_jpeg(lit, dark)) for n, lit, dark in views] for views in plane_views]
    from app.bench.scenes import station_frames

    frames = station_frames(rig, rng, FRAMES // 2, variants=(("plain", False, None, False),
                                                              ("ambient+dark", False, 0.45, True)))
    true_mis = [_misalignment(truth, f) for f in frames]
    truth_err = _errors(true_mis, [_true_misalignment(f) for f in frames])
    cam = calibrate_camera(camera_views, target=target)
    variants = [(p, True) for p in POSES] + ([(min(POSES), False)] if not circles else [])
    rows = []
    for poses, with_dark in variants:
        views = [(p.name, p.beam, [(n, lit, dark if with_dark else None) for n, lit, dark in plane_views[i][:poses]])
                 for i, p in enumerate(truth.planes)]
        pc = calibrate_planes(cam.camera, views, target=target, camera_views=cam.refinement.views,
                              circle_radius_mm=cam.circle_radius_mm, beam_radius_mm=rig.beam_radius_mm)
        rec = pc.calibration
        R, pixel = frame_turn(rec.camera, truth.camera, pixels=np.concatenate(list(stripe_pixels(pc.refinement).values())))
        worst = [0.0, 0.0]
        for p, q in zip(rec.planes, truth.planes):
            at = rig.nominal[q.beam][0]
            at = at + (q.offset_mm - q.normal @ at) * q.normal
            a, o = plane_error(replace(p, normal=R @ p.normal, point=R @ p.point), q, at)
            worst = [max(worst[0], a), max(worst[1], o)]
        err = _errors([_misalignment(rec, f) for f in frames], true_mis)
        pred = pc.quality["predicted"]
        rows.append({"rig": rig_name, "seed": seed, "poses": poses, "dark": with_dark, "pixel": pixel,
                     "plane_deg": worst[0], "plane_mm": worst[1], "mis_angle": err[0], "mis_offset": err[1],
                     "true_angle": truth_err[0], "true_offset": truth_err[1],
                     "sigma_angle": pred["angle_deg"], "sigma_offset": pred["offset_mm"],
                     "covered": err[0] <= 2 * pred["angle_deg"] and err[1] <= 2 * pred["offset_mm"],
                     "warned": bool(pc.warnings), "model": pc.refinement.model, "dropped": len(pc.refinement.dropped)})
    return rows


def _misalignment(cal, frame) -> dict | None:
    m = Pipeline(cal, radius_mm=frame.rig.beam_radius_mm).measure(frame.image, frame.dark)
    if not all(b.found for b in m.beams):
        return None
    return misalignment(*(b.axis() for b in m.beams))


def _true_misalignment(frame) -> dict:
    axes = []
    for b in frame.beams:
        planes = frame.rig.calibration.planes_of(b.label)
        pts = np.array([b.centre_mm + (p.offset_mm - p.normal @ b.centre_mm) / (p.normal @ b.direction) * b.direction
                        for p in planes])
        axes.append(Axis(b.label, pts, b.direction))
    return misalignment(*axes)


def _errors(got: list[dict | None], ref: list[dict | None]) -> tuple[float, float]:
    """The largest differences of angle and offset over the frames both measured."""
    pairs = [(g, r) for g, r in zip(got, ref) if g is not None and r is not None]
    if not pairs:
        return math.inf, math.inf
    return (max(abs(g["angle_deg"] - r["angle_deg"]) for g, r in pairs),
            max(abs(g["offset_mm"] - r["offset_mm"]) for g, r in pairs))


COLUMNS = (("rig", "rig", "{}"), ("seed", "seed", "{}"), ("poses", "poses", "{}"), ("dark", "dark", "{}"),
           ("pixel", "pixel px", "{:.3f}"), ("plane_deg", "plane deg", "{:.4f}"), ("plane_mm", "plane mm", "{:.3f}"),
           ("mis_angle", "mis deg", "{:.4f}"), ("mis_offset", "mis mm", "{:.3f}"),
           ("sigma_angle", "sigma deg", "{:.4f}"), ("sigma_offset", "sigma mm", "{:.3f}"),
           ("covered", "in 2 sigma", "{}"), ("true_angle", "true-cal deg", "{:.4f}"),
           ("true_offset", "true-cal mm", "{:.3f}"), ("warned", "warned", "{}"), ("model", "distortion", "{}"))


def calibration_check(draws: int = 2, seed: int = 2026, rigs: tuple[str, ...] = ("station", "wide", "circles")) -> tuple[str, bool]:
    """``draws`` draws on each rig, two at a time; the table, the targets and whether they are met."""
    from concurrent.futures import ProcessPoolExecutor

    jobs = [(r, seed + k) for r in rigs for k in range(draws)]
    with ProcessPoolExecutor(max_workers=2) as pool:
        rows = [row for rs in pool.map(_draw, *zip(*jobs)) for row in rs]
    widths = [max(len(h), *(len(f.format(r[k])) for r in rows)) for k, h, f in COLUMNS]
    lines = ["  ".join(h.rjust(w) for (_, h, _), w in zip(COLUMNS, widths))]
    for r in rows:
        lines.append("  ".join(f.format(r[k]).rjust(w) for (k, _, f), w in zip(COLUMNS, widths)))
    lines += ["", "mis: the misalignment (angle, offset) with the recovered calibration against the true one, the "
              "largest over the draw's station frames; sigma: the calibration's predicted standard deviation of it; "
              "true-cal: the true calibration's own error against the truth; plane: the worst plane, turned back; "
              "pixel: the camera's pixel map after the best turn of its frame (RMS where the stripes fall)", ""]
    ok = True
    main = [r for r in rows if r["poses"] == min(POSES) and r["dark"]]
    for key, limit in TARGETS.items():
        worst = max(r[key] for r in main)
        met = worst <= limit
        ok &= met
        lines.append(f"target {key} <= {limit:g} with {min(POSES)} poses: worst {worst:.4g}: {'met' if met else 'MISSED'}")
    covered = np.mean([r["covered"] for r in rows if r["dark"]])
    ok &= covered >= COVERAGE_TARGET
    lines.append(f"target: predicted sigma covers the error (2 sigma) on >= {100 * COVERAGE_TARGET:g} % of draws: "
                 f"{100 * covered:.0f} %: {'met' if covered >= COVERAGE_TARGET else 'MISSED'}")
    ratio = max(max(r["mis_angle"] / max(r["true_angle"], 1e-9), r["mis_offset"] / max(r["true_offset"], 1e-9))
                for r in main)
    lines.append(f"moonshot: within 2x of the true calibration's own error: worst ratio {ratio:.2f}: "
                 f"{'met' if ratio <= 2 else 'missed'}")
    lit = [r for r in rows if not r["dark"]]
    if lit:
        paired = [(r, next(m for m in main if m["rig"] == r["rig"] and m["seed"] == r["seed"])) for r in lit]
        lines.append("lit views alone (no dark view), 8 poses, against the same views with dark ones: misalignment "
                     + ", ".join(f"{r['rig']}/{r['seed']} {r['mis_angle']:.4f} deg {r['mis_offset']:.3f} mm "
                                 f"(with dark {m['mis_angle']:.4f}, {m['mis_offset']:.3f})" for r, m in paired))
    return "\n".join(lines), ok
