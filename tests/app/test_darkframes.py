"""``background_subtraction = "auto"`` (app/darkframes.py): dark frames when a beam's refusal
names one as its remedy and the room has light; none in a dark room. Frames are synthetic
arrays whose room light and stripe light are set here, so the truth is known."""

import numpy as np

from app.darkframes import AMBIENT_SHARE, QUIET_PAIRS, RETRY_S, AutoDark
from app.frames import MeasuredFrame
from hardware.camera import Frame
from vision.measure import surface_remedies
from vision.results import BeamMeasurement, Measurement

MISFIT = surface_remedies(radius_given=True, dark_given=False)


class Frames:
    """What AutoDark switches: a LitFrames' background flag and its why."""

    background = False
    background_why = ""


def _measured(i: int, *, refused: str | None, room: int, stripe: int = 120) -> MeasuredFrame:
    """Frame ``i``: a stripe of ``stripe`` grey levels over a room lit at ``room`` (the dark frame)."""
    dark = np.full((64, 80), room, np.uint8)
    lit = dark.copy()
    lit[30:34, 10:70] = room + stripe
    beams = (BeamMeasurement("L", refused is None, "fit", reason=refused), BeamMeasurement("K", True, "fit"))
    frame = Frame(i, 0.0, frozenset({"L1"}), lit, dark)
    return MeasuredFrame(i, 0.0, {}, frame=frame, measurement=Measurement(beams, (), 1.0), captured=float(i))


def test_dark_frames_come_for_a_refusal_a_dark_frame_may_cure_and_stay_in_room_light():
    frames, now = Frames(), [0.0]
    auto = AutoDark(frames, clock=lambda: now[0])
    auto.on_frame(_measured(1, refused="stripe of plane L1 not found: is projector L1 on ...", room=40))
    assert not frames.background  # no dark frame cures a missing stripe
    auto.on_frame(_measured(2, refused=f"stripes on planes L1, L2 do not fit one cylinder (rms 2.1 mm): {MISFIT}", room=40))
    assert frames.background and "on since frame 2" in frames.background_why and "beam L" in frames.background_why
    for i in range(3, 3 + 3 * QUIET_PAIRS):  # room light under the stripes: a third of theirs
        auto.on_frame(_measured(i, refused=None, room=40))
    assert frames.background


def test_not_while_the_station_does_something_else():
    """A calibration's board, a move: what the pipeline refuses then is no beam's; nor on a
    frame captured before the capture ended (the board still in the camera's queue)."""
    frames, busy, resumed = Frames(), [True], [-1.0]
    auto = AutoDark(frames, idle=lambda measured: not busy[0] and measured.captured > resumed[0])
    refused = f"stripes on planes L1, L2 do not fit one cylinder (rms 2.1 mm): {MISFIT}"
    auto.on_frame(_measured(1, refused=refused, room=40))
    assert not frames.background
    busy[0], resumed[0] = False, 2.5  # captured at 2: before the capture ended
    auto.on_frame(_measured(2, refused=refused, room=40))
    assert not frames.background
    auto.on_frame(_measured(3, refused=refused, room=40))
    assert frames.background


def test_in_a_dark_room_they_stop_and_are_not_tried_again_at_once():
    frames, now = Frames(), [0.0]
    auto = AutoDark(frames, clock=lambda: now[0])
    textured = f"stripes on planes L1, L2 do not fit one cylinder (rms 2.1 mm): {MISFIT}"
    auto.on_frame(_measured(1, refused=textured, room=40))
    assert frames.background
    room = int(AMBIENT_SHARE * 120 / 2)  # half the share: nothing to divide out
    for i in range(2, 2 + QUIET_PAIRS):
        assert frames.background
        auto.on_frame(_measured(i, refused=textured, room=room))
    assert not frames.background and "divides out nothing" in frames.background_why
    now[0] += RETRY_S / 2
    auto.on_frame(_measured(20, refused=textured, room=room))
    assert not frames.background  # the refusal stands, naming its remedy
    now[0] += RETRY_S
    auto.on_frame(_measured(21, refused=textured, room=room))
    assert frames.background  # tried again
