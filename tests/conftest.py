"""Shared fixtures: rendered scenes with their truth. Scenes that take seconds to render
(the calibration views) are rendered once per run and shared by the tests that read them."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from vision.calibration.targets import Charuco
from vision.calibration import Camera
from vision.render import render
from vision.rigs import (camera_calibration_views, charuco_texture, misaligned_beam, station_rig, thesis_direction,
                         thesis_rig)

CHARUCO = Charuco("DICT_4X4_50", 18.0)  # on the 9x6 board of 30 mm squares



@pytest.fixture(scope="session")
def station():
    return station_rig()


@pytest.fixture(scope="session")
def thesis():
    return thesis_rig()


@pytest.fixture(scope="session")
def station_frame(station):
    """A misaligned station frame with a wall behind the beams, and its beams."""
    rng = np.random.default_rng(7)
    beams = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=5, max_shift_mm=15) for lab in ("L", "K"))
    return render(station.scene(beams, wall=True), rng), beams


@pytest.fixture(scope="session")
def thesis_frame(thesis):
    rng = np.random.default_rng(3)
    beams = (thesis.beam("L", direction=thesis_direction(-10, -10)),)
    return render(thesis.scene(beams), rng), beams


@pytest.fixture
def write_png(tmp_path):
    def write(name: str, image: np.ndarray):
        path = tmp_path / name
        assert cv2.imwrite(str(path), image)
        return path
    return write


@pytest.fixture(scope="session")
def small_rig():
    """The station at 640x512 (same field of view, barrel distortion), to keep renders quick."""
    cam = Camera(640, 512, np.array([[450.0, 0, 320.6], [0, 450.0, 255.2], [0, 0, 1]]),
                 np.array([-0.12, 0.03, 0.0004, -0.0003, 0.0]))
    return dataclasses.replace(station_rig(), camera=cam)


@pytest.fixture(scope="session")
def checkerboard_views(small_rig):
    """Fourteen camera views of the 9x6 checkerboard (30 mm), tilted 25-55 deg."""
    return camera_calibration_views(small_rig, np.random.default_rng(1), 14, min_tilt_deg=25, max_tilt_deg=55)


@pytest.fixture(scope="session")
def charuco_views(small_rig):
    """Twenty camera views of the ChArUco board, every third one near the image's edge."""
    texture = charuco_texture(CHARUCO.board(9, 6, 30.0))
    return camera_calibration_views(small_rig, np.random.default_rng(22), 20, toward_edges_every=3,
                                    min_tilt_deg=25, max_tilt_deg=55, texture=texture)
