"""How well one frame could tell a beam's axis at best: the information its stripes carry.

A beam's stripes tell its axis through where they lie: each stripe's centre along the
image of the beam's generator at each point. The least variance any unbiased estimator of
those positions can reach is the Cramer-Rao bound, the inverse of the Fisher information
that the frame's noise-free light and its noise give: per image pixel, the square of the
stripe light's slope along the generator over the pixel's noise variance (the sensor's
read and shot noise and the quantisation's). Summed over the pixels nearest each point of
the true stripe and carried to the axis through how far a shift of the stripe moves its
point off the true cylinder, it bounds the axis' direction and its position at the light
planes. It is the bench's measure of *whether one frame carries the information* a found
beam needs (its two sigmas within the accuracy), made from the truth alone: the scene's
noise-free render, the sensor's noise and the true beam, none of the pipeline. A beam whose
bound is past the accuracy's sigma cannot be found right by any estimator of its stripes'
positions, however good. What the brightness of the light says (it changes with the
pose too) is left out: a centre estimator does not read it, and it rests on knowing the
surface's reflectance.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np
from scipy.spatial import cKDTree

from vision.calibration import Calibration
from vision.geometry import perpendicular_basis, silhouette_distance_px
from vision.render import Beam, camera_rays, hit_beam
from vision.sensor import Sensor, noise_sigma

SAMPLES = 4096  # points around the beam's circumference at which each plane's stripe is sampled
REACH_PX = 12.0  # pixels farther than this from every point of a stripe tell nothing of it
SILHOUETTE_PX = 2.0  # a stripe's light this near the silhouette is cut by it


class Bound(NamedTuple):
    """The least standard deviations of a beam's axis one frame allows."""

    direction_deg: float  # of the direction, both tilts combined
    position_mm: float  # of the axis at its light planes, the larger of the two


def information_bounds(beam: Beam, calibration: Calibration, sensor: Sensor, radiance: np.ndarray,
                       dark_radiance: np.ndarray, others: tuple[Beam, ...] = ()) -> dict[bool, Bound]:
    """The Cramer-Rao bound of a beam's axis from its stripes' positions in one frame, with
    its radius given (True) and free (False): one Fisher information, two unknowns' sets.

    Args:
        beam: The true beam.
        calibration: The rig's true camera and light planes.
        sensor: The frame's sensor (its noise and grey levels).
        radiance: (H, W) the frame's noise-free radiance, every projector on
            (``render_radiance``); its light less ``dark_radiance`` is the projectors'.
        dark_radiance: (H, W) the same with every projector off.
        others: The scene's other solids (a finger, a tube, a bolt): the stripe's points
            they hide from the camera tell nothing of it, nor do the pixels they fill, lit
            by the same plane as they may be.

    Returns:
        The bounds; infinite where the stripes do not fix the axis (a plane's stripe unseen).
    """
    unbounded = {given: Bound(math.inf, math.inf) for given in (True, False)}
    cam = calibration.camera
    d = beam.direction / np.linalg.norm(beam.direction)
    e1, e2 = perpendicular_basis(d)
    light = (radiance - dark_radiance).astype(np.float32)
    # Saturated pixels tell nothing; each pixel's noise, quantisation's included.
    var = noise_sigma(radiance, sensor).astype(np.float64) ** 2 + (1.0 / (sensor.grey_levels - 1)) ** 2 / 12
    info_scale = np.where(radiance < 1.0, 1.0 / var, 0.0)
    phi = np.linspace(0.0, 2 * math.pi, SAMPLES, endpoint=False)
    radial = np.outer(np.cos(phi), e1) + np.outer(np.sin(phi), e2)  # outward normals
    rows, levers = [], []
    for plane in calibration.planes_of(beam.label):
        on_surface = beam.centre_mm + beam.radius_mm * radial
        t = (plane.offset_mm - on_surface @ plane.normal) / (plane.normal @ d)
        points = on_surface + t[:, None] * d
        seen = np.einsum("ij,ij->i", radial, -points) > 0  # facing the camera
        uv = cam.project(points)
        inside = seen & (uv[:, 0] >= 1) & (uv[:, 1] >= 1) & (uv[:, 0] < cam.width - 2) & (uv[:, 1] < cam.height - 2)
        if not inside.any():
            return unbounded
        seen_px = uv[inside].astype(np.float32)
        at = cv2.remap(light, seen_px[:, :1], seen_px[:, 1:], cv2.INTER_LINEAR)[:, 0]
        lit = np.zeros(len(points), bool)
        # In the plane's light, not shadowed or hidden: against the stripe's median light, not
        # its brightest (a projector's glint may be many times the rest).
        lit[np.flatnonzero(inside)] = at > 0.1 * max(float(np.median(at)), 1e-9)
        # Near the silhouette a stripe's light is cut by it (its pixels partly the background's
        # and its image's slope against the axis without bound): the centres are read off it.
        lit &= silhouette_distance_px(cam, beam.centre_mm, d, beam.radius_mm, uv) > SILHOUETTE_PX
        for other in others:  # the ray from the camera to the point meets the other first
            lit &= ~np.isfinite(hit_beam(other, np.zeros(3), points, np.ones(len(points))))
        points, uv, radial_k, t = points[lit], uv[lit], radial[lit], t[lit]
        if len(points) < 3:
            return unbounded
        # One point per pixel of image arc: the pixels' information is shared out among them.
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])
        pick = np.unique(np.searchsorted(arc, np.arange(0.0, arc[-1], 1.0)))
        points, uv, radial_k, t = points[pick], uv[pick], radial_k[pick], t[pick]
        # The image of the generator through each point, and a shift along it as a radial
        # move of the point that the camera ray and the plane place there.
        gen = cam.project(points + d) - uv
        gen /= np.linalg.norm(gen, axis=1, keepdims=True)
        moved = plane.triangulate(cam.undistort(uv + 0.5 * gen))
        off = moved - beam.centre_mm
        mm_per_px = (np.linalg.norm(off - np.outer(off @ d, d), axis=1) - beam.radius_mm) / 0.5
        info = _information(light, info_scale, uv, gen, cam, beam, others)
        # The radial residual's change with each unknown: two tilts of the direction (about
        # the beam's centre), two offsets across it, and the radius.
        jac = np.stack([-t * (radial_k @ e1), -t * (radial_k @ e2), -(radial_k @ e1), -(radial_k @ e2),
                        -np.ones(len(t))], axis=1)
        ok = np.abs(mm_per_px) > 1e-9
        rows.append(jac[ok] / mm_per_px[ok, None] * np.sqrt(info[ok])[:, None])
        levers.append(float(((plane.offset_mm - beam.centre_mm @ plane.normal) / (plane.normal @ d))))
    a = np.concatenate(rows)
    fisher = a.T @ a
    lever = np.array(levers)
    bounds = {}
    for given, n in ((True, 4), (False, 5)):  # the radius is the fifth unknown
        try:
            cov = np.linalg.inv(fisher[:n, :n])[:4, :4]
        except np.linalg.LinAlgError:
            return unbounded
        pos = cov[2, 2] + cov[3, 3] + 2 * lever * (cov[0, 2] + cov[1, 3]) + lever ** 2 * (cov[0, 0] + cov[1, 1])
        bounds[given] = Bound(math.degrees(math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))),
                              float(np.sqrt(np.maximum(pos, 0.0)).max()))
    return bounds


def _information(light: np.ndarray, info_scale: np.ndarray, uv: np.ndarray, gen: np.ndarray, cam, beam: Beam,
                 others: tuple[Beam, ...]) -> np.ndarray:
    """Each stripe point's Fisher information on its shift along the generator, 1/px^2:
    over the pixels nearer it than any other point (within ``REACH_PX``) whose ray meets the
    beam before any of ``others``, the light's slope along its generator squared, over the
    pixel's noise variance."""
    h, w = light.shape
    x0, y0 = (np.floor(uv.min(axis=0) - REACH_PX)).astype(int)
    x1, y1 = (np.ceil(uv.max(axis=0) + REACH_PX)).astype(int)
    x0, y0, x1, y1 = max(x0, 1), max(y0, 1), min(x1, w - 2), min(y1, h - 2)
    box = light[y0 - 1:y1 + 2, x0 - 1:x1 + 2]
    gy, gx = np.gradient(box)
    gy, gx = gy[1:-1, 1:-1], gx[1:-1, 1:-1]
    ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    dist, nearest = cKDTree(uv).query(np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float),
                                      distance_upper_bound=REACH_PX)
    near = np.isfinite(dist)
    g = gen[nearest[near]]
    slope = gx.ravel()[near] * g[:, 0] + gy.ravel()[near] * g[:, 1]
    per_pixel = slope * slope * info_scale[y0:y1 + 1, x0:x1 + 1].ravel()[near]
    if others:
        rays = camera_rays(cam, 1)[y0:y1 + 1, x0:x1 + 1].reshape(-1, 3)[near]
        t = hit_beam(beam, np.zeros(3), rays, np.full(len(rays), np.inf))
        for other in others:
            per_pixel[hit_beam(other, np.zeros(3), rays, t) < t] = 0.0
    return np.bincount(nearest[near], weights=per_pixel, minlength=len(uv))
