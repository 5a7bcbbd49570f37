"""The information bound (app/bench/bound.py) against two independent truths: the
Cramer-Rao bound from finite differences of the renderer itself (the beam moved, the image
rendered again), and the scatter of the pipeline's own results over fresh noise, which no
estimator can take below the bound."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from app.bench.bound import information_bounds
from vision.geometry import angle_between_deg, perpendicular_basis, unit
from vision.measure import Pipeline
from vision.render import Beam, render_radiance
from vision.rigs import misaligned_beam
from vision.sensor import expose, noise_sigma


@pytest.fixture(scope="module")
def faint(station):
    """A station frame whose stripes are some 40 grey levels over a bright room's 150, as
    the stress set's low contrast: its noise-free light, every projector on and off."""
    rng = np.random.default_rng(21)
    beams = tuple(misaligned_beam(station, label, rng, max_tilt_deg=5, max_shift_mm=15) for label in ("L", "K"))
    scene = station.scene(beams, ambient=0.8)
    scene = replace(scene, projectors=tuple(replace(p, power=40 / 255 / (0.8 * 0.7)) for p in scene.projectors))
    return scene, beams, render_radiance(scene), render_radiance(scene, frozenset())


def _finite_difference_bound_deg(scene, beam) -> float:
    """The direction's Cramer-Rao bound, radius given, by rendering the beam moved: the
    image's change with two tilts and two offsets, less what changes its brightness (only
    the stripes' move along the generator kept, as a centre estimator reads them), and
    none of the pixels the silhouette crosses."""
    lit = frozenset(p.name for p in scene.projectors if p.name.startswith(beam.label))
    i = next(k for k, b in enumerate(scene.beams) if b.label == beam.label)
    base_lit, base_dark = render_radiance(scene, lit), render_radiance(scene, frozenset())
    e1, e2 = perpendicular_basis(beam.direction)
    steps = [(lambda b, h, e=e: replace(b, direction=unit(b.direction + h * e)), 2e-4) for e in (e1, e2)]
    steps += [(lambda b, h, e=e: replace(b, centre_mm=b.centre_mm + h * e), 0.02) for e in (e1, e2)]
    keep = base_lit < 1.0
    derivs = []
    for move, h in steps:
        light = []
        for sign in (1, -1):
            moved = replace(scene, beams=scene.beams[:i] + (move(beam, sign * h),) + scene.beams[i + 1:])
            dark = render_radiance(moved, frozenset())
            keep &= np.abs(dark - base_dark) <= 0.05 * np.maximum(dark, base_dark)  # the silhouette
            light.append(render_radiance(moved, lit).astype(np.float64) - dark)
        derivs.append((light[0] - light[1]) / (2 * h))
    keep = cv2.erode(keep.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    stripe = base_lit.astype(np.float64) - base_dark
    var = noise_sigma(base_lit, scene.sensor).astype(np.float64) ** 2 + (1 / 255) ** 2 / 12
    ends = scene.camera.project(np.array([beam.centre_mm - 20 * beam.direction, beam.centre_mm + 20 * beam.direction]))
    g = unit(ends[1] - ends[0])
    gy, gx = np.gradient(stripe)
    slope = gx * g[0] + gy * g[1]
    w = keep / var

    def box(a):
        return cv2.boxFilter(a, -1, (11, 11), normalize=False)

    den = box(slope * slope * w)
    shifts = [-box(d * slope * w) / np.where(den > 0, den, np.inf) for d in derivs]  # px along g per unit move
    fisher = np.einsum("kij,lij,ij->kl", np.array(shifts), np.array(shifts), slope * slope * w)
    cov = np.linalg.inv(fisher)
    return math.degrees(math.sqrt(cov[0, 0] + cov[1, 1]))


def _fingered(faint, station):
    """The faint frame with a 5 mm rod (a gripper's finger) in front of the first beam's
    first stripe, across it, in that stripe's light plane: lit by it, hiding part of the
    stripe and shadowing more. The scene, its light and the finger."""
    scene, beams, _, _ = faint
    beam = beams[0]
    plane = station.calibration.planes_of(beam.label)[0]
    crossing = beam.centre_mm + (plane.offset_mm - plane.normal @ beam.centre_mm) / (plane.normal @ beam.direction) * beam.direction
    toward = unit(-unit(crossing) + (unit(crossing) @ plane.normal) * plane.normal)  # to the camera, in the plane
    finger = Beam("finger", crossing + (beam.radius_mm + 5.0 + 10.0) * toward, plane.normal, 5.0, 60.0, albedo=0.7)
    scene = replace(scene, beams=scene.beams + (finger,))
    return scene, beams, render_radiance(scene), render_radiance(scene, frozenset()), (finger,)


@pytest.mark.slow  # eighteen renders each
@pytest.mark.parametrize("fingered", [False, True], ids=["clear", "a lit finger in front"])
def test_the_bound_agrees_with_finite_differences_of_the_renderer(faint, station, fingered):
    scene, beams, radiance, dark, others = _fingered(faint, station) if fingered else (*faint, ())
    beam = beams[0]
    bound = information_bounds(beam, station.calibration, scene.sensor, radiance, dark, others)[True]
    direct = _finite_difference_bound_deg(scene, beam)
    # Two ways to the same information (pixels shared among the stripe's points, against the
    # image's own change, which a finger in front keeps as the beam moves): within a fifth
    # of each other.
    assert 0.8 < bound.direction_deg / direct < 1.25, (bound, direct)


def test_no_estimator_scatters_less_than_the_bound_and_the_pipeline_comes_near_it(faint, station):
    scene, beams, radiance, dark = faint
    pipeline = Pipeline(station.calibration, radius_mm=station.beam_radius_mm)
    rng = np.random.default_rng(5)
    errors = {b.label: [] for b in beams}
    for _ in range(40):
        m = pipeline.measure(expose(radiance, scene.sensor, rng))
        for truth in beams:
            got = m.beam(truth.label)
            if got.fit is not None:
                d = got.fit.direction
                errors[truth.label].append(math.radians(angle_between_deg(truth.direction, d if d @ truth.direction > 0 else -d)))
    for truth in beams:
        bound = information_bounds(truth, station.calibration, scene.sensor, radiance, dark)[True]
        e = np.array(errors[truth.label])
        assert len(e) == 40, truth.label
        spread = math.degrees(math.sqrt(np.mean(e ** 2)))  # the direction's RMS error, both tilts
        # Forty draws know an RMS to about 8 %: below the bound by three times that would be
        # an estimator better than any (the bound overstates the information). Within three
        # times it the pipeline's centres use most of it (1.2-2 times on the stress set).
        assert 0.75 * bound.direction_deg <= spread <= 3 * bound.direction_deg, (truth.label, spread, bound)
