"""The bench's rig for a user's calibration, measured end to end against its own truth."""

import numpy as np
import pytest

from app.bench.scenes import rig_from_calibration, station_frames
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


def test_the_speed_bench_loads_a_revisions_pipeline_beside_this_one(station, station_frame, tmp_path):
    """``--speed-against`` times two pipelines in one process: the revision's package loads as
    ``vision_base`` and measures what this one does (HEAD against HEAD: the same numbers), and
    a revision git does not know is refused by name."""
    from app.bench.speed import ROOT, _base_package

    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    base_measure, base_calibration = _base_package("HEAD", tmp_path)
    assert base_measure.__name__ == "vision_base.measure"
    image, _ = station_frame
    now = Pipeline(station.calibration, radius_mm=25.0).measure(image)
    then = base_measure.Pipeline(base_calibration.Calibration.from_dict(station.calibration.to_dict()),
                                 radius_mm=25.0).measure(image)
    for a, b in zip(now.beams, then.beams):
        assert a.found and b.found
        assert np.allclose(a.axis_points_mm, b.axis_points_mm)
    with pytest.raises(ValueError, match="no-such-revision"):
        _base_package("no-such-revision", tmp_path / "other")
