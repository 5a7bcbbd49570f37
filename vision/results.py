"""What one frame's measurement gives: each light plane's stripe with what was derived from
it, each beam's axis (or why not), and the frame's beams together; ``to_json()`` is the
schema printed by ``trussalign measure``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vision.axis import Corners, CylinderFit
from vision.calibration import LightPlane
from vision.geometry import Axis
from vision.stripes import Stripe


def short_reason(reason: str) -> str:
    """The first words of a beam's reason for not being found, before its figures (for labels
    and tallies): e.g. ``"implausible radius"``, ``"too uncertain to act on"``."""
    return reason.split(":")[0].split(" (")[0]


@dataclass(frozen=True)
class PlaneStripe:
    """A stripe assigned to a light plane, with what was derived from it."""

    plane: LightPlane
    stripe: Stripe
    points_mm: np.ndarray  # (N, 3) triangulated centre points, camera frame
    centre_px: np.ndarray  # (N, 2) the centre points those came from, distorted pixels
    corners: Corners | None
    corner_point_mm: np.ndarray | None  # the 1988 method's point of this plane
    weights: np.ndarray | None = None  # (N,) relative inverse variances of the points' radial residuals
    # (2, N) what blur may do to the points' radial residuals, mm, a
    # pattern per row: the curved line's pull toward its centre of curvature
    # (``vision.bias.blur_curve_px``) and its shift where the stripe's light changes along it
    # (``vision.bias.blur_slope_px``), or where they were undone what may be left of them
    # (``BLUR_LEFT``); None with the radius given and a sheet not measured.
    blur_mm: np.ndarray | None = None
    # (N,) what shifting this stripe as a whole does to its points' radial residuals, mm, by
    # its profiles' mean skew, what dividing by the albedo moved them and what texture may
    # move it by (``vision.centring.recentre``, ``vision.bias.texture_shift_px``): a shift no residual shows.
    skew_mm: np.ndarray | None = None


@dataclass(frozen=True)
class BeamMeasurement:
    """The measured axis of one beam, or why it could not be measured."""

    label: str
    found: bool
    method: str
    reason: str | None = None
    direction: np.ndarray | None = None
    axis_points_mm: np.ndarray | None = None  # (k, 3), one per light plane, calibration order
    radius_mm: float | None = None
    rms_mm: float | None = None
    direction_sigma_deg: float | None = None
    position_sigma_mm: float | None = None
    axis_points_sigma_mm: np.ndarray | None = None  # (k,) the axis' sigma where it crosses each plane
    stripes: tuple[PlaneStripe, ...] = ()
    fit: CylinderFit | None = None
    note: str | None = None  # a found beam: what decided between cylinders, when the stripes alone could not

    def to_json(self) -> dict[str, Any]:
        if not self.found:
            return {"label": self.label, "found": False, "reason": self.reason}
        return {
            **({"note": self.note} if self.note else {}),
            "label": self.label,
            "found": True,
            "method": self.method,
            "direction": _round(self.direction, 7),
            "axis_points": [_round(p, 4) for p in self.axis_points_mm],
            "radius_mm": _round(self.radius_mm, 4),
            "rms_mm": _round(self.rms_mm, 4),
            "direction_sigma_deg": _round(self.direction_sigma_deg, 5),
            "position_sigma_mm": _round(self.position_sigma_mm, 5),
            "axis_points_sigma_mm": None if self.axis_points_sigma_mm is None else _round(self.axis_points_sigma_mm, 5),
        }

    def axis(self) -> Axis:
        """The measured axis with its standard deviations (0 where the method has none).

        Raises:
            ValueError: the beam was not found.
        """
        if not self.found:
            raise ValueError(f"beam {self.label} not found: {self.reason}")
        return Axis(self.label, np.asarray(self.axis_points_mm, dtype=float), np.asarray(self.direction, dtype=float),
                    self.direction_sigma_deg or 0.0, self.position_sigma_mm or 0.0)


@dataclass(frozen=True)
class Measurement:
    """Every beam of the calibration, measured from one frame."""

    beams: tuple[BeamMeasurement, ...]
    stripes: tuple[Stripe, ...]
    elapsed_ms: float

    def beam(self, label: str) -> BeamMeasurement:
        return next(c for c in self.beams if c.label == label)

    def axes(self) -> dict[str, Axis]:
        """The axes of the beams found, by label, in calibration order."""
        return {c.label: c.axis() for c in self.beams if c.found}

    def to_json(self) -> dict[str, Any]:
        return {"elapsed_ms": round(self.elapsed_ms, 3), "cylinders": [b.to_json() for b in self.beams]}  # the published key


def _round(value, digits: int):
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        return [round(float(v), digits) for v in value]
    return round(float(value), digits)
