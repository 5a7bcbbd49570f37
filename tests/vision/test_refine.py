"""The joint refinement against independent truth, and its predicted misalignment sigma
against the scatter of the errors over draws.

The observations are made without the renderer: the true camera projects each target's
points and the line where each light plane crosses its target, with Gaussian noise of a
known size; the refinement starts from a camera, poses and planes that are off."""

import dataclasses

import cv2
import numpy as np
import pytest

from vision.geometry import Axis, rotation_about
from vision.planner import misalignment
from vision.calibration.quality import _arc_pixels, _axes, predicted_misalignment
from vision.calibration.refine import View, refine
from vision.rigs import camera_board, plane_board
from vision.calibration.targets import Target

TARGET = Target("checkerboard", 9, 6, 30.0)
NOISE_PX = 0.05  # target points
STRIPE_NOISE_PX = 0.1


def _views(rig, rng, start_camera, n_camera=8, n_plane=4):
    """Noisy observations of the true rig, with starting poses solved through ``start_camera``."""
    cam = rig.camera
    pts = TARGET.points()
    views = []

    def observe(board, name, plane=None):
        px = cam.project(pts @ board.R.T + board.t) + rng.normal(0, NOISE_PX, (len(pts), 2))
        ok, rvec, tvec = cv2.solvePnP(pts, px, start_camera.matrix, start_camera.distortion)
        stripe = None
        if plane is not None:
            # The light plane meets the target's plane in a line: on the target, (n . R) (x, y) = d - n . t.
            n = plane.normal
            a, b = n @ board.R[:, 0], n @ board.R[:, 1]
            c = plane.offset_mm - n @ board.t
            w, h = TARGET.size_mm()
            if abs(a) > abs(b):
                y = np.linspace(5, h - 5, 80)
                xy = np.stack([(c - b * y) / a, y], axis=1)
            else:
                x = np.linspace(5, w - 5, 80)
                xy = np.stack([x, (c - a * x) / b], axis=1)
            xy = xy[(xy[:, 0] > 0) & (xy[:, 0] < w) & (xy[:, 1] > 0) & (xy[:, 1] < h)]
            on = np.column_stack([xy, np.zeros(len(xy))]) @ board.R.T + board.t
            stripe = cam.project(on) + rng.normal(0, STRIPE_NOISE_PX, (len(on), 2))
        views.append(View(name, np.arange(len(pts)), px, cv2.Rodrigues(rvec)[0], tvec.ravel(),
                          None if plane is None else plane.name, stripe))

    for k in range(n_camera):
        observe(camera_board(rig, rng, min_tilt_deg=25.0, max_tilt_deg=55.0), f"cam{k}")
    for i, plane in enumerate(rig.calibration.planes):
        for k in range(n_plane):
            observe(plane_board(rig, i, rng), f"{plane.name}-{k}", plane)
    return views


def _start(rig):
    """A camera and planes off the truth, as OpenCV's first calibration and the planes' own fits leave them."""
    cam = rig.camera
    K = cam.matrix.copy()
    K[0, 0] += 2.0
    K[1, 1] -= 1.5
    K[0, 2] -= 1.2
    start_camera = dataclasses.replace(cam, matrix=K, distortion=cam.distortion + [0.004, -0.002, 0.0002, 0, 0])
    planes = tuple(dataclasses.replace(p, normal=rotation_about(np.array([0, 1.0, 0]), 0.003) @ p.normal,
                                       point=p.point + 0.4 * p.normal) for p in rig.calibration.planes)
    return start_camera, planes


@pytest.mark.slow
def test_joint_refinement_recovers_the_rig_and_its_sigma_covers_the_misalignment_error(small_rig):
    rig = small_rig
    truth = rig.calibration
    start_camera, start_planes = _start(rig)
    # Beams misaligned by a known amount, where the station measures them; their stripes'
    # pixels through the true calibration are the observations both calibrations measure.
    beams = {"L": rig.nominal["L"],
             "K": (rig.nominal["K"][0] + [0, 2.0, -3.0], rotation_about(np.array([0, 0, 1.0]), 0.01) @ rig.nominal["K"][1])}
    pixels = {k: _arc_pixels(truth.camera, p, *beams[p.beam], rig.beam_radius_mm) for k, p in enumerate(truth.planes)}
    true_mis = misalignment(*(Axis(lab, *ax) for lab, ax in _axes(truth.camera, truth.planes, pixels, beams,
                                                                    rig.beam_radius_mm).items()))
    ratios = []
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        ref = refine(start_camera, TARGET, _views(rig, rng, start_camera), start_planes, model="k1 k2 p1 p2")
        sd = dict(zip(ref.parameter_names, np.sqrt(np.diag(ref.covariance))))
        K, K0 = ref.camera.matrix, truth.camera.matrix
        # Each parameter within 4 of its own sigmas of the truth (k3, not fitted, is 0 in the truth).
        for name, got, want in (("fx", K[0, 0], K0[0, 0]), ("fy", K[1, 1], K0[1, 1]), ("cx", K[0, 2], K0[0, 2]),
                                ("cy", K[1, 2], K0[1, 2]), ("k1", ref.camera.distortion[0], truth.camera.distortion[0])):
            assert abs(got - want) < 4 * sd[name], (seed, name, got, want, sd[name])
        # The scatters re-read from the residuals are the noise put in.
        assert 0.8 * NOISE_PX * np.sqrt(2) < ref.target_rms_px < 1.25 * NOISE_PX * np.sqrt(2)
        pred = predicted_misalignment(ref, beam_radius_mm=rig.beam_radius_mm)
        got = misalignment(*(Axis(lab, *ax) for lab, ax in _axes(ref.camera, ref.planes, pixels, beams,
                                                                   rig.beam_radius_mm).items()))
        ratios.append((abs(got["angle_deg"] - true_mis["angle_deg"]) / pred["angle_deg"],
                       abs(got["offset_mm"] - true_mis["offset_mm"]) / pred["offset_mm"]))
    ratios = np.array(ratios)
    # The predicted sigma covers the error: within 2 sigma on nearly every draw (a Gaussian
    # error's 95 %: 5 of 6 at least; a sigma half the truth would cover some 4 of 6), never
    # beyond 4; and it is not inflated either (the errors' RMS at least a fifth of sigma).
    assert (ratios < 2).sum(axis=0).min() >= 5 and ratios.max() < 4, ratios
    assert np.sqrt(np.mean(ratios ** 2, axis=0)).min() > 0.2, ratios
