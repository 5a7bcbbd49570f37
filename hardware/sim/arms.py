"""The simulated arms and the beams they hold.

Frames: ``cam`` is the camera frame; ``base_L`` the base frame of arm L; ``beam`` the
frame of a beam (origin at its middle, x along its axis). ``T_cam_base`` is the pose of an
arm's base in the camera frame (the hand-eye transform): ``p_cam = R p_base + t``.
"""

from __future__ import annotations

import threading


from vision.geometry import Transform
from vision.render import Beam


class SimArms:
    """The simulated arms' current beam poses, shared by the controller and the camera.

    Attributes:
        T_cam_base: For each arm label, the pose of its base in the camera frame (truth).
        version: Increases whenever a pose changes, so that the camera renders anew.
    """

    def __init__(self, T_cam_base: dict[str, Transform], T_base_beam: dict[str, Transform],
                 *, radius_mm: float, length_mm: float):
        self.T_cam_base = dict(T_cam_base)
        self._T_base_beam = dict(T_base_beam)
        self.home = dict(T_base_beam)
        self.radius_mm = radius_mm
        self.length_mm = length_mm
        self.version = 0
        self._lock = threading.Lock()

    @property
    def labels(self) -> list[str]:
        return list(self._T_base_beam)

    def pose(self, label: str) -> Transform:
        with self._lock:
            return self._T_base_beam[label]

    def set_pose(self, label: str, T_base_beam: Transform) -> None:
        with self._lock:
            self._T_base_beam[label] = T_base_beam
            self.version += 1

    def beams_cam(self) -> tuple[Beam, ...]:
        """The beams in the camera frame, for the renderer."""
        with self._lock:
            poses = dict(self._T_base_beam)
        out = []
        for label, T in poses.items():
            T_cam_beam = self.T_cam_base[label] @ T
            out.append(Beam(label, T_cam_beam.t.copy(), T_cam_beam.R[:, 0].copy(), self.radius_mm, self.length_mm))
        return tuple(out)
