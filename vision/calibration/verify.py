"""The calibration's health, checked with a gauge: a straight reference bar of known radius
laid across every light plane, in several poses.

A straight bar is one axis: the part of it each beam's planes see must measure coaxial
with the part the other beam's planes see, whatever the pose, and of the bar's radius.
Each pose is measured as the station measures (the radius given, when it is), and again with
the radius free, so that the radius can be judged;
the figures are the bar's radius error per part, its straightness between the parts (the
misalignment between them, ``vision.planner.misalignment``) and the spread of that between
poses. A pose fails when its misalignment exceeds four of its standard deviations (the
measurement's own, and the calibration's predicted ones, ``Calibration.predicted_sigma``)
or its radius is off by more than four of its standard deviations and ``RADIUS_TOLERANCE``
of it (a gauge's own tolerance): something the calibration does not know of itself (a
plane moved, the camera knocked).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vision.calibration import Calibration
from vision.measure import Pipeline
from vision.planner import misalignment, misalignment_sigma

LIMIT_SIGMAS = 4.0
RADIUS_TOLERANCE = 0.002  # of the bar's radius: beyond its 4 sigma, what a gauge's own tolerance allows


@dataclass(frozen=True)
class PoseCheck:
    """One pose of the bar: its figures, or why it could not be measured."""

    name: str
    found: bool
    reason: str | None = None
    radius_error_mm: dict[str, float] | None = None
    angle_deg: float | None = None
    offset_mm: float | None = None
    angle_sigma_deg: float | None = None
    offset_sigma_mm: float | None = None
    failed: tuple[str, ...] = ()


@dataclass(frozen=True)
class VerifyReport:
    poses: list[PoseCheck]
    radius_mm: float | None

    @property
    def measured(self) -> list[PoseCheck]:
        return [p for p in self.poses if p.found]

    @property
    def healthy(self) -> bool:
        return bool(self.measured) and not any(p.failed for p in self.measured)

    def summary(self) -> dict:
        m = self.measured
        if not m:
            return {"healthy": False, "poses": len(self.poses), "measured": 0}
        angles = [p.angle_deg for p in m]
        offsets = [p.offset_mm for p in m]
        radius = [abs(e) for p in m for e in (p.radius_error_mm or {}).values()]
        return {"healthy": self.healthy, "poses": len(self.poses), "measured": len(m),
                "angle_deg_max": max(angles), "offset_mm_max": max(offsets),
                "angle_deg_spread": float(np.std(angles)), "offset_mm_spread": float(np.std(offsets)),
                "radius_error_mm_max": max(radius) if radius else None,
                "failed": [p.name for p in m if p.failed]}


def verify(calibration: Calibration, frames: list[tuple[str, np.ndarray, np.ndarray | None]], *,
           radius_mm: float | None = None) -> VerifyReport:
    """Measure the bar in each frame ``(name, image, dark or None)`` and judge the calibration.

    Args:
        radius_mm: The bar's radius; None judges the straightness alone.
    """
    beams = [b for b in calibration.beams if len(calibration.planes_of(b)) >= 2]
    if len(beams) < 2:
        raise ValueError("the calibration has fewer than two beams of two planes: a bar across them cannot be judged")
    a, b = beams[:2]
    calib_sigma = calibration.predicted_sigma or {"angle_deg": 0.0, "offset_mm": 0.0}
    free = Pipeline(calibration, radius_mm=None)
    given = free if radius_mm is None else Pipeline(calibration, radius_mm=radius_mm)
    poses = []
    for name, image, dark in frames:
        # The straightness as the station measures (the radius given when known); the radius free.
        parts = {x.label: x for x in given.measure(image, dark).beams if x.label in (a, b)}
        radii = parts if given is free else {x.label: x for x in free.measure(image, dark).beams}
        missing = [f"{lab}: {x.reason}" for lab, x in parts.items() if not x.found]
        if missing:
            poses.append(PoseCheck(name, False, "; ".join(missing)))
            continue
        ax_a, ax_b = parts[a].axis(), parts[b].axis()
        mis = misalignment(ax_a, ax_b)
        sig = misalignment_sigma(ax_a, ax_b, (parts[a].direction_sigma_deg, parts[a].position_sigma_mm),
                                 (parts[b].direction_sigma_deg, parts[b].position_sigma_mm))
        s_angle = math.hypot(sig["angle_deg"], calib_sigma["angle_deg"])
        s_offset = math.hypot(sig["offset_mm"], calib_sigma["offset_mm"])
        radius_error = None if radius_mm is None else {lab: radii[lab].radius_mm - radius_mm for lab in (a, b)
                                                       if radii[lab].found}
        failed = []
        if mis["angle_deg"] > LIMIT_SIGMAS * s_angle:
            failed.append(f"angle {mis['angle_deg']:.4f} deg > {LIMIT_SIGMAS:g} sigma ({s_angle:.4f})")
        if mis["offset_mm"] > LIMIT_SIGMAS * s_offset:
            failed.append(f"offset {mis['offset_mm']:.4f} mm > {LIMIT_SIGMAS:g} sigma ({s_offset:.4f})")
        for lab, e in (radius_error or {}).items():
            s_r = radii[lab].fit.radius_sigma_mm if radii[lab].fit is not None else 0.0
            if abs(e) > LIMIT_SIGMAS * s_r + RADIUS_TOLERANCE * radius_mm:
                failed.append(f"radius of {lab} off by {e:+.3f} mm (more than {LIMIT_SIGMAS:g} sigma, {s_r:.3f} mm, "
                              f"and {100 * RADIUS_TOLERANCE:g} %)")
        poses.append(PoseCheck(name, True, None, radius_error, mis["angle_deg"], mis["offset_mm"], s_angle, s_offset,
                               tuple(failed)))
    return VerifyReport(poses, radius_mm)
