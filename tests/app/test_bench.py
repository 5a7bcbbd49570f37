"""The bench's rig for a user's calibration, measured end to end against its own truth."""

import numpy as np

from app.bench import rig_from_calibration, station_frames
from vision.geometry import angle_between_deg
from vision.measure import Pipeline


def test_a_rig_from_a_calibration_finds_every_beam(station):
    """Posed by ``rig_from_calibration``, the station's stripes are short and shallow arcs
    (the planes seen at 12 deg): none may be taken for a wall's straight line."""
    rig = rig_from_calibration(station.calibration)
    frames = station_frames(rig, np.random.default_rng(2026), 3, set_name="calibration",
                            variants=(("plain", False, None, False),))
    pipeline = Pipeline(station.calibration, radius_mm=rig.beam_radius_mm)
    for frame in frames:
        m = pipeline.measure(frame.image)
        assert not [s for s in m.stripes if not s.traced]  # no wall here: nothing is set aside
        for truth in frame.beams:
            got = m.beam(truth.label)
            assert got.found, got.reason
            assert angle_between_deg(got.direction, truth.direction) < 0.05
