"""Small geometric helpers on lines and directions (camera frame, mm), and a fast median."""

from __future__ import annotations

import math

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
