"""Hand-eye calibration of an arm on the running station: where its base stands in the
camera frame, from known moves of its beam (``POST /calibration/arms/{label}``)."""

from __future__ import annotations

import time

import numpy as np

from app.audit import AuditLog
from app.frames import FramePipeline, NoFrame
from app.loop import ApprovalLoop
from app.refusals import Conflict, NotFound
from hardware.controllers import Controllers
from hardware.motion import MoveState
from vision.calibration.calibrate import ArmObservation, solve_hand_eye
from vision.geometry import Transform, rotation_from_rotvec_deg, rotvec_deg_from_rotation, unit


def calibrate_arm(label: str, *, frames: FramePipeline, loop: ApprovalLoop, controllers: Controllers, audit: AuditLog,
                  who: str, rotation_deg: float = 5.0, translation_mm: float = 20.0, averaged: int = 6) -> dict:
    """Find arm ``label``'s base frame in camera coordinates from known moves.

    Rotations about the base's three axes and translations along them, each measured
    before and after (``averaged`` frames), then the same moves undone in reverse order and
    a last correction from the controller's readback; the least-squares base pose replaces
    the loop's, and is returned. The move each arm really made is read back from the
    controller's STATUS (its encoders), so its actuation error does not count.

    Returns:
        ``arm``, ``rotvec_deg`` and ``translation_mm`` (as in ``[arms.LABEL]``), the residuals
        ``rms_deg`` and ``rms_mm``, and the number of ``moves``.

    Raises:
        NotFound: no arm ``label``.
        Conflict: the station is busy, e-stopped or in fault, a move did not finish, or the
            beam was not measured.
        CalibrationRefused: the observations do not determine the pose.
    """
    link = controllers
    if label not in link.arms:
        raise NotFound(f"no arm {label!r} (the controllers drive {', '.join(link.arms) or 'none'})")
    if link.models[label].kind != "cartesian":
        raise Conflict(f"arm {label} is a {link.models[label].mechanism} joint arm: hand-eye calibration by its "
                       f"base's axes needs a cartesian arm; give [arms.{label}] rotvec_deg and translation_mm "
                       "from the mechanism's drawing")

    def axis_now(after_s: float) -> tuple[np.ndarray, np.ndarray]:
        got = []
        while len(got) < averaged:
            try:
                measured = frames.fresh(after_s)
            except NoFrame as exc:
                raise Conflict(str(exc)) from None
            after_s = measured.captured
            axis = measured.axes.get(label)
            if axis is None:
                raise Conflict(f"beam {label} not measured after the move: {measured.missing.get(label, 'not found')}")
            got.append((axis.points_mm.mean(axis=0), axis.direction))
        d0 = got[0][1]
        return (np.mean([g[0] for g in got], axis=0),
                unit(np.mean([g[1] * np.sign(g[1] @ d0) for g in got], axis=0)))

    def pose_now() -> Transform:
        rotvec, trans = link.read_status()["poses"][label]
        return Transform.from_rotvec_deg(rotvec, trans)

    def move(rotvec, trans) -> None:
        m = link.move(label, rotvec, trans)
        if m.state == MoveState.ACCEPTED:
            link.wait(m)
        audit.record("command", who=who, arm=label, rotvec_deg=list(rotvec), translation_mm=list(trans), required=True,
                     state=m.state.value, reason=m.reason, phase="calibration")
        if m.state != MoveState.DONE:
            raise Conflict(f"calibration move of arm {label}: {m.state.value} {m.reason}")

    plan = [(np.eye(3)[k] * rotation_deg, np.zeros(3)) for k in range(3)] + \
           [(np.zeros(3), np.eye(3)[k] * translation_mm) for k in range(3)]
    observations, done = [], []
    audit.record("calibration", who=who, arm=label, phase="start")
    with loop.suspended(f"calibrating arm {label}", who):
        start = pose_now()
        try:
            before = axis_now(time.monotonic())
            for rotvec, trans in plan:
                T0 = pose_now()
                move(rotvec, trans)
                done.append((rotvec, trans))
                T1 = pose_now()
                after = axis_now(time.monotonic())
                D = T1 @ T0.inverse()  # the move made: T1 = D T0
                observations.append(ArmObservation(D.R, D.t, before, after))
                before = after
        finally:
            for rotvec, trans in reversed(done):  # put the beam back where it was
                R = rotation_from_rotvec_deg(rotvec)
                move(rotvec_deg_from_rotation(R.T), -(R.T @ np.asarray(trans, float)))
            if done:  # the arm missed each move a little: one last move from its readback
                D = start @ pose_now().inverse()
                move(D.rotvec_deg, D.t)
    result = solve_hand_eye(observations)
    T_cam_base = Transform(result.R_cam_base, result.t_cam_base)
    loop.set_base_pose(label, T_cam_base)
    out = {"arm": label, "rotvec_deg": T_cam_base.rotvec_deg.tolist(), "translation_mm": T_cam_base.t.tolist(),
           "rms_deg": result.rms_deg, "rms_mm": result.rms_mm, "moves": len(observations)}
    audit.record("calibration", who=who, phase="done", **out)
    return out
