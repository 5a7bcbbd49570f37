"""``calibrate verify``: a straight bar across every plane passes with the true calibration
and is flagged with a plane moved by a millimetre."""

import dataclasses

import numpy as np
import pytest

from vision.calibration import Calibration
from vision.rigs import bar_frames
from vision.calibration.verify import verify


def _bar_frames(rig, n=3, seed=5):
    return [(f"pose{k}", image, None) for k, (_, image) in enumerate(bar_frames(rig, n, np.random.default_rng(seed)))]


@pytest.mark.slow
def test_a_straight_bar_passes_and_a_moved_plane_is_flagged(small_rig):
    frames = _bar_frames(small_rig)
    good = verify(small_rig.calibration, frames, radius_mm=25.0)
    assert good.healthy and len(good.measured) == 3, good.poses
    for p in good.measured:  # each within its own 4 sigma (what "healthy" means), independently re-checked
        assert p.angle_deg < 4 * p.angle_sigma_deg and p.offset_mm < 4 * p.offset_sigma_mm
    # Plane K2 moved 1 mm along its normal (a bumped projector): the bar's K part tilts by
    # about 1 mm over the 170 mm between K1 and K2, some 0.3 deg.
    planes = tuple(dataclasses.replace(p, point=p.point + 1.0 * p.normal) if p.name == "K2" else p
                   for p in small_rig.calibration.planes)
    bad = verify(Calibration(small_rig.camera, planes), frames, radius_mm=25.0)
    assert not bad.healthy and len(bad.summary()["failed"]) == 3
    assert all(any("angle" in f for f in p.failed) for p in bad.measured)
    assert bad.summary()["angle_deg_max"] > 0.2  # 1 mm over 170 mm is 0.34 deg


def test_verify_refuses_a_calibration_of_one_beam(small_rig):
    cal = Calibration(small_rig.camera, small_rig.calibration.planes_of("L"))
    with pytest.raises(ValueError, match="fewer than two beams of two planes"):
        verify(cal, [], radius_mm=25.0)
