"""Shared fixtures: rendered scenes with their truth (each test renders its own)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vision.render import render
from vision.rigs import misaligned_beam, station_rig, thesis_direction, thesis_rig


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
