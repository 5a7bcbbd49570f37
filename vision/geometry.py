"""Small geometric helpers on lines and directions (camera frame, mm), rigid transforms,
and a fast median.

Frames are carried in names: ``T_cam_base`` is the pose of an arm's base in the camera
frame (``p_cam = T_cam_base.apply(p_base)``); ``T_base_beam`` a beam's pose in its arm's base.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` scaled to unit length."""
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def angle_between_deg(u: np.ndarray, v: np.ndarray) -> float:
    """Angle between two lines' directions in degrees, in [0, 90] (vector signs ignored)."""
    c = abs(float(np.dot(u, v)) / (np.linalg.norm(u) * np.linalg.norm(v)))
    return math.degrees(math.acos(min(1.0, c)))


def distance_to_line(p: np.ndarray, point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Distance of points ``p`` (..., 3) from the line through ``point`` along ``direction``."""
    d = unit(direction)
    v = np.asarray(p, dtype=np.float64) - point
    return np.linalg.norm(v - (v @ d)[..., None] * d, axis=-1)


def line_plane_intersection(point: np.ndarray, direction: np.ndarray,
                            normal: np.ndarray, offset: float) -> np.ndarray:
    """Where the line ``point + t * direction`` meets the plane ``normal . p = offset``."""
    t = (offset - normal @ point) / (normal @ direction)
    return point + t * direction


def perpendicular_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors that with unit ``d`` form a right-handed orthonormal frame."""
    dx, dy, dz = float(d[0]), float(d[1]), float(d[2])
    # e1 = d x (1, 0, 0), or d x (0, 1, 0) when d is near x; written out, this runs
    # in the fit's inner loop.
    if abs(dx) < 0.9:
        e1 = (0.0, dz, -dy)
    else:
        e1 = (-dz, 0.0, dx)
    n = math.sqrt(e1[0] ** 2 + e1[1] ** 2 + e1[2] ** 2)
    e1 = (e1[0] / n, e1[1] / n, e1[2] / n)
    e2 = (dy * e1[2] - dz * e1[1], dz * e1[0] - dx * e1[2], dx * e1[1] - dy * e1[0])
    return np.array(e1), np.array(e2)


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation matrix about unit ``axis`` by ``angle_rad``, right-hand rule."""
    x, y, z = unit(axis)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1 - math.cos(angle_rad)) * (k @ k)


def median(x: np.ndarray) -> float:
    """Median of a 1-D array (the upper middle for even counts).

    ``np.median`` costs tens of microseconds of overhead on the few hundred values of a
    stripe; a partition costs a few.
    """
    x = np.asarray(x).ravel()
    k = len(x) // 2
    return float(np.partition(x, k)[k])


def rotation_from_rotvec_deg(rotvec_deg) -> np.ndarray:
    """(3, 3) rotation of a rotation vector (axis times angle, degrees)."""
    v = np.asarray(rotvec_deg, dtype=float)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    return rotation_about(v / angle, math.radians(angle))


def rotvec_deg_from_rotation(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis times angle, degrees) of a rotation matrix."""
    c = (np.trace(R) - 1) / 2
    angle = math.acos(max(-1.0, min(1.0, c)))
    if angle < 1e-12:
        return np.zeros(3)
    if angle > math.pi - 1e-6:
        # Near 180 deg the antisymmetric part vanishes; take the axis from R + I.
        m = (R + np.eye(3)) / 2
        return math.degrees(angle) * unit(m[:, int(np.argmax(np.diag(m)))])
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(angle))
    return math.degrees(angle) * axis


@dataclass(frozen=True)
class Transform:
    """A rigid transform ``p_parent = R @ p_child + t`` (mm); ``T_parent_child``."""

    R: np.ndarray
    t: np.ndarray

    @staticmethod
    def identity() -> "Transform":
        return Transform(np.eye(3), np.zeros(3))

    @staticmethod
    def from_rotvec_deg(rotvec_deg, translation_mm) -> "Transform":
        return Transform(rotation_from_rotvec_deg(rotvec_deg), np.asarray(translation_mm, dtype=float))

    def __matmul__(self, other: "Transform") -> "Transform":
        return Transform(self.R @ other.R, self.R @ other.t + self.t)

    def inverse(self) -> "Transform":
        return Transform(self.R.T, -self.R.T @ self.t)

    def apply(self, p: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` of the child frame in the parent frame."""
        return np.asarray(p) @ self.R.T + self.t

    @property
    def rotvec_deg(self) -> np.ndarray:
        return rotvec_deg_from_rotation(self.R)


@dataclass(frozen=True)
class Axis:
    """A measured beam axis (camera frame): where it crosses each of the beam's light
    planes, its direction, and the measurement's standard deviations (0 when unknown)."""

    label: str
    points_mm: np.ndarray  # (k, 3), k >= 2
    direction: np.ndarray  # (3,) unit, from the first point towards the last
    direction_sigma_deg: float = 0.0
    position_sigma_mm: float = 0.0

    @property
    def midpoint_mm(self) -> np.ndarray:
        return 0.5 * (self.points_mm[0] + self.points_mm[-1])

    @property
    def half_span_mm(self) -> float:
        """Half the distance between the axis' first and last light-plane crossings."""
        return 0.5 * float(np.linalg.norm(self.points_mm[-1] - self.points_mm[0]))


def silhouette_distance_px(camera, centre_mm: np.ndarray, direction: np.ndarray, radius_mm: float,
                           uv: np.ndarray) -> np.ndarray:
    """How far image points lie from a cylinder's silhouette, px: from the nearer of the
    images of its two generators whose surface the camera (at the origin) sees edge-on.

    Edge-on where the outward normal ``n = cos e1 + sin e2`` is perpendicular to the ray
    to its point: ``n . (c + r n) = 0``, i.e. ``cos (c . e1) + sin (c . e2) = -r``.
    Infinite everywhere when the camera is inside the cylinder.

    Args:
        camera: Projects camera-frame points to distorted pixels (``Camera.project``).
        centre_mm, direction, radius_mm: The cylinder (a point of its axis, its direction).
        uv: (N, 2) distorted pixels.
    """
    d = unit(direction)
    e1, e2 = perpendicular_basis(d)
    a, b = float(centre_mm @ e1), float(centre_mm @ e2)
    rho, base = math.hypot(a, b), math.atan2(b, a)
    dist = np.full(len(uv), np.inf)
    if rho <= radius_mm:
        return dist
    for sign in (1, -1):
        phi = base + sign * math.acos(-radius_mm / rho)
        edge = centre_mm + radius_mm * (math.cos(phi) * e1 + math.sin(phi) * e2)
        ends = camera.project(np.array([edge - 200 * d, edge + 200 * d]))
        line = ends[1] - ends[0]
        rel = uv - ends[0]
        dist = np.minimum(dist, np.abs(line[0] * rel[:, 1] - line[1] * rel[:, 0]) / np.linalg.norm(line))
    return dist
