"""What a calibration's own uncertainty does to what the station acts on, and where its
views were.

``predicted_misalignment`` carries the joint refinement's covariance (``vision.calibration.refine``) to
the misalignment between two beams (their angle, and the offset of one's axis points from
the other's axis): beams of a given radius are put where the light planes' stripes were
calibrated (each beam's axis along its planes' mean normal, through the mean of its
stripes' points), the stripes they would show are projected into the image, and those same
pixels are measured again through calibrations moved along each parameter; the Jacobian of
the misalignment's error then takes the covariance to it (linear propagation,
``J C J^T``). The figures are standard deviations: of the angle error across the beams'
axis (the larger of its two components), and of the offset error at the worst axis point.

``coverage`` maps where the target's points fell in the image, and at which depths.
"""

from __future__ import annotations

import math

import numpy as np

from vision.axis import fit_cylinder
from vision.calibration import Camera, LightPlane
from vision.geometry import perpendicular_basis, unit
from vision.calibration.refine import Refinement, on_target

ARC_POINTS = 120


def _beams(ref: Refinement) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for k, p in enumerate(ref.planes):
        out.setdefault(p.beam, []).append(k)
    return out


def stripe_points_mm(ref: Refinement) -> dict[str, np.ndarray]:
    """Per plane, its calibration stripes' points (camera frame, mm), where they met the target."""
    out: dict[str, list[np.ndarray]] = {}
    for v in ref.views:
        if v.plane is None:
            continue
        out.setdefault(v.plane, []).append(on_target(ref.camera, v.R, v.t_mm, v.stripe_px))
    return {k: np.concatenate(v) for k, v in out.items()}


def nominal_beams(ref: Refinement) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each beam's axis (point, direction) where its planes' stripes were calibrated."""
    pts = stripe_points_mm(ref)
    out = {}
    for label, ks in _beams(ref).items():
        normals = [ref.planes[k].normal for k in ks]
        d = unit(np.sum([n * np.sign(n @ normals[0]) for n in normals], axis=0))
        centres = [pts[ref.planes[k].name].mean(axis=0) for k in ks if ref.planes[k].name in pts]
        if centres:
            out[label] = (np.mean(centres, axis=0), d)
    return out


def _arc_pixels(camera: Camera, plane: LightPlane, point: np.ndarray, d: np.ndarray, radius_mm: float) -> np.ndarray:
    """The pixels of the stripe a beam shows in one light plane: its part of the plane's
    section of the cylinder that faces the camera."""
    n = plane.normal
    c = point + (plane.offset_mm - n @ point) / (n @ d) * d  # the axis' crossing with the plane
    e1, e2 = perpendicular_basis(d)
    phi = np.linspace(0, 2 * np.pi, ARC_POINTS, endpoint=False)
    radial = np.outer(np.cos(phi), e1) + np.outer(np.sin(phi), e2)
    # On the cylinder's surface: c + r * radial, slid along d back into the light plane.
    surf = c + radius_mm * radial
    surf = surf + ((plane.offset_mm - surf @ n) / (n @ d))[:, None] * d
    facing = np.einsum("ij,ij->i", radial, -surf) > 0.05 * np.linalg.norm(surf, axis=1)
    return camera.project(surf[facing])


def _axes(camera: Camera, planes: tuple[LightPlane, ...], pixels: dict[int, np.ndarray],
          start: dict[str, tuple[np.ndarray, np.ndarray]], radius_mm: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each beam's axis measured from fixed pixels through a calibration (radius given):
    its points where the axis crosses the beam's planes, and its direction."""
    out = {}
    for label, (p0, d0) in start.items():
        ks = [k for k in pixels if planes[k].beam == label]
        pts = np.concatenate([planes[k].triangulate(camera.undistort(pixels[k])) for k in ks])
        fit = fit_cylinder(pts, p0, d0, radius_mm, radius_fixed=True)
        d = fit.direction * np.sign(fit.direction @ d0)
        crossings = np.array([fit.point_mm + (planes[k].offset_mm - planes[k].normal @ fit.point_mm)
                              / (planes[k].normal @ d) * d for k in ks])
        out[label] = (crossings, d)
    return out


def predicted_misalignment(ref: Refinement, *, beam_radius_mm: float) -> dict | None:
    """The misalignment's standard deviations that the calibration's uncertainty alone
    gives (see the module docstring), or None with fewer than two beams of two planes.

    Returns:
        ``{"angle_deg": ..., "offset_mm": ..., "beams": [L, K], "radius_mm": ...}``.
    """
    start = {lab: ax for lab, ax in nominal_beams(ref).items()
             if sum(p.beam == lab for p in ref.planes) >= 2}
    if len(start) < 2:
        return None
    a, b = list(start)[:2]
    start = {a: start[a], b: start[b]}
    pixels = {k: _arc_pixels(ref.camera, p, *start[p.beam], beam_radius_mm)
              for k, p in enumerate(ref.planes) if p.beam in start}
    base = _axes(ref.camera, ref.planes, pixels, start, beam_radius_mm)
    e1, e2 = perpendicular_basis(base[a][1])

    def error_vector(axes) -> np.ndarray:
        """The misalignment's parts: the relative direction across the axis (deg, 2) and
        each axis point's offset from the other beam's axis (mm, 2 per point)."""
        (pa, da), (pb, db) = axes[a], axes[b]
        rel = np.degrees(da - db)
        out = [rel @ e1, rel @ e2]
        for pts, (q, d) in ((pa, (pb[0], db)), (pb, (pa[0], da))):
            for p in pts:
                v = p - q
                v = v - (v @ d) * d
                out += [v @ e1, v @ e2]
        return np.array(out)

    y0 = error_vector(base)
    sd = np.sqrt(np.diag(ref.covariance))
    J = np.empty((len(y0), len(sd)))
    for i, s in enumerate(sd):
        delta = np.zeros(len(sd))
        delta[i] = 0.5 * s
        plus = error_vector(_axes(*ref.perturbed(delta), pixels, start, beam_radius_mm))
        minus = error_vector(_axes(*ref.perturbed(-delta), pixels, start, beam_radius_mm))
        J[:, i] = (plus - minus) / s
    C = J @ ref.covariance @ J.T

    def largest(block: np.ndarray) -> float:
        return float(math.sqrt(max(0.0, np.linalg.eigvalsh(block).max())))

    angle = largest(C[:2, :2])
    offset = max(largest(C[k:k + 2, k:k + 2]) for k in range(2, len(y0), 2))
    return {"angle_deg": angle, "offset_mm": offset, "beams": [a, b], "radius_mm": beam_radius_mm}


COVERAGE_GRID = (8, 6)  # cells across and down the image


def coverage(camera: Camera, ref: Refinement) -> dict:
    """Where the refinement's target points fell (camera and plane views), and the targets' depths."""
    return coverage_of(camera.width, camera.height, [v.points_px for v in ref.views],
                       [float(v.t_mm[2]) for v in ref.views])


def coverage_of(width: int, height: int, points_px: list[np.ndarray], depths_mm: list[float] = ()) -> dict:
    """Per cell of an 8 x 6 grid over the image, how many of the points fell in it; the
    fraction of cells with any; the depths' range (None without depths)."""
    cols, rows = COVERAGE_GRID
    grid = np.zeros((rows, cols), int)
    for pts in points_px:
        c = np.clip((pts[:, 0] / width * cols).astype(int), 0, cols - 1)
        r = np.clip((pts[:, 1] / height * rows).astype(int), 0, rows - 1)
        np.add.at(grid, (r, c), 1)
    return {"grid": grid.tolist(), "cells_covered": float((grid > 0).mean()),
            "depth_mm": [min(depths_mm), max(depths_mm)] if depths_mm else None}


_ZONES = (("top left", "top", "top right"), ("left", "middle", "right"), ("bottom left", "bottom", "bottom right"))


def coverage_advice(cov: dict) -> list[str]:
    """Where in the image no view put the target (the zones of a 3 x 3 split)."""
    grid = np.array(cov["grid"])
    rows, cols = grid.shape
    empty = []
    for i in range(3):
        for j in range(3):
            cells = grid[i * rows // 3:(i + 1) * rows // 3, j * cols // 3:(j + 1) * cols // 3]
            if (cells == 0).mean() > 0.5:
                empty.append(_ZONES[i][j])
    return empty


def coverage_map(cov: dict) -> str:
    """The coverage grid as text: ``.`` no point, then ``1``-``9`` by tenths of the fullest cell."""
    grid = np.array(cov["grid"])
    top = max(1, int(grid.max()))
    return "\n".join("".join("." if v == 0 else str(min(9, 1 + int(9 * v / top))) for v in row) for row in grid)
