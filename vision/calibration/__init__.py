"""The calibration model: one camera and its light planes, all in the camera frame.

The package is the calibration family: this model (the one loader and saver), and how a
calibration is made and judged: ``targets`` (boards and their views), ``calibrate`` (camera,
then planes), ``refine`` (the joint refinement), ``quality`` (what its uncertainty leaves
on the misalignment) and ``verify`` (the check with a reference bar).

The file format (JSON, millimetres, OpenCV camera frame: X right, Y down, Z forward,
pixel centres at integer coordinates)::

    {"units": "mm",
     "camera": {"width": 1280, "height": 1024,
                "matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                "distortion": [k1, k2, p1, p2, k3]},
     "planes": [{"name": "L1", "cylinder": "L", "normal": [nx, ny, nz],
                 "point": [px, py, pz]}, ...]}

Unknown extra keys are kept (``Calibration.extra``) and written back unchanged.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

class CalibrationError(ValueError):
    """A calibration file or dictionary that cannot be used, with the field at fault."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with OpenCV's 5-coefficient distortion model.

    Attributes:
        width: Image width in pixels.
        height: Image height in pixels.
        matrix: (3, 3) intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
        distortion: (5,) coefficients ``k1, k2, p1, p2, k3``.
    """

    width: int
    height: int
    matrix: np.ndarray
    distortion: np.ndarray

    def distort(self, xy_norm: np.ndarray) -> np.ndarray:
        """Apply the lens: undistorted normalised coordinates to distorted pixels.

        Args:
            xy_norm: (N, 2) normalised coordinates ``(x/z, y/z)``.

        Returns:
            (N, 2) pixel coordinates, as ``cv2.projectPoints`` gives them.
        """
        xy = np.asarray(xy_norm, dtype=np.float64).reshape(-1, 2)
        xd, yd = _distort(xy[:, 0], xy[:, 1], self.distortion)
        k = self.matrix
        return np.stack([k[0, 0] * xd + k[0, 2], k[1, 1] * yd + k[1, 2]], axis=1)

    def undistort(self, points_px: np.ndarray) -> np.ndarray:
        """Map distorted pixel coordinates to undistorted normalised coordinates.

        Newton's method on the distortion model, to 1e-11 in normalised units (1e-8 px),
        started from OpenCV's ``undistortPoints`` (whose 5 fixed-point iterations leave up to
        hundredths of a pixel at the corners of a wide-angle lens; a Newton step or two then
        finishes it, in 0.6 of the time Newton takes from the distorted point); points that
        have no inverse (outside the radius where the polynomial folds back) give NaN.

        Args:
            points_px: (N, 2) pixel coordinates as seen in the image.

        Returns:
            (N, 2) normalised coordinates ``(x/z, y/z)`` in the camera frame.
        """
        uv = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        if len(uv) > _CHUNK:  # temporaries that fit in cache: ten times faster on a full image
            return np.concatenate([self.undistort(uv[i:i + _CHUNK]) for i in range(0, len(uv), _CHUNK)])
        k = self.matrix
        xd = (uv[:, 0] - k[0, 2]) / k[0, 0]
        yd = (uv[:, 1] - k[1, 2]) / k[1, 1]
        if len(uv) == 0:
            return np.zeros((0, 2))
        x, y = cv2.undistortPoints(uv.reshape(-1, 1, 2), k, self.distortion).reshape(-1, 2).T.copy()
        for _ in range(20):
            fx, fy = _distort(x, y, self.distortion)
            ex, ey = fx - xd, fy - yd
            err = np.maximum(np.abs(ex), np.abs(ey))
            if not err.max() > 1e-11:  # NaN-safe: diverged points stop it too
                break
            a, b, d = _distort_jacobian(x, y, self.distortion)
            det = a * d - b * b
            x = x - (d * ex - b * ey) / det
            y = y - (a * ey - b * ex) / det
        # Beyond the radius where the polynomial folds back there is no inverse.
        bad = ~(err < 1e-9)
        x[bad] = np.nan
        y[bad] = np.nan
        return np.stack([x, y], axis=1)

    def image_shift(self, xy_norm: np.ndarray, shift_norm: np.ndarray) -> np.ndarray:
        """Pixel shifts of small shifts of undistorted normalised points, to first order
        (the lens' Jacobian at each point applied to its shift).

        Args:
            xy_norm: (N, 2) undistorted normalised coordinates of the points.
            shift_norm: (N, 2) their shifts, normalised units.

        Returns:
            (N, 2) shifts in the (distorted) image, pixels.
        """
        xy = np.asarray(xy_norm, dtype=np.float64).reshape(-1, 2)
        a, b, d = _distort_jacobian(xy[:, 0], xy[:, 1], self.distortion)
        ex, ey = shift_norm[:, 0], shift_norm[:, 1]
        return np.stack([a * ex + b * ey, b * ex + d * ey], axis=1) * (self.matrix[0, 0], self.matrix[1, 1])

    def undistort_shift(self, xy_norm: np.ndarray, shift_px: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates of points shifted slightly in the image.

        To first order: the inverse of the lens' Jacobian at each point applied to its
        shift, far cheaper than undistorting the shifted points anew.

        Args:
            xy_norm: (N, 2) undistorted normalised coordinates of the points.
            shift_px: (N, 2) their shifts in the (distorted) image, pixels.

        Returns:
            (N, 2) normalised coordinates of the shifted points.
        """
        xy = np.asarray(xy_norm, dtype=np.float64).reshape(-1, 2)
        k = self.matrix
        ex, ey = shift_px[:, 0] / k[0, 0], shift_px[:, 1] / k[1, 1]
        a, b, d = _distort_jacobian(xy[:, 0], xy[:, 1], self.distortion)
        det = a * d - b * b
        return xy + np.stack([d * ex - b * ey, a * ey - b * ex], axis=1) / det[:, None]

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points (N, 3), mm, z > 0, to distorted pixels (N, 2)."""
        p_cam = np.asarray(p_cam, dtype=np.float64).reshape(-1, 3)
        return self.distort(p_cam[:, :2] / p_cam[:, 2:3])

    def to_dict(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "height": self.height,
            "matrix": self.matrix.tolist(),
            "distortion": self.distortion.tolist(),
        }


@dataclass(frozen=True)
class LightPlane:
    """One projector's light plane ``normal . p_cam = offset_mm``.

    Attributes:
        name: The plane's name, e.g. ``"L1"``.
        beam: Label of the beam this plane's stripe falls on, e.g. ``"L"``.
        normal: (3,) unit normal in the camera frame.
        point: (3,) a point on the plane, camera frame, mm.
        sheet_mm: The light sheet's thickness as the standard deviation of its light across
            the plane, mm, measured at calibration (``vision.calibration.sheet``), or None
            (not measured: a stripe's whole width is then taken as blur).
        sheet_sigma_mm: That measurement's standard deviation, mm.
    """

    name: str
    beam: str  # the file's key "cylinder", kept as published
    normal: np.ndarray
    point: np.ndarray
    sheet_mm: float | None = None
    sheet_sigma_mm: float = 0.0

    @property
    def sheet_lower_mm(self) -> float | None:
        """The sheet's thickness at two standard deviations below its measurement (at least
        0), or None: what the blur's bound takes (a thinner sheet leaves more to blur)."""
        return None if self.sheet_mm is None else max(0.0, self.sheet_mm - 2.0 * self.sheet_sigma_mm)

    @property
    def offset_mm(self) -> float:
        """Signed distance of the plane from the camera centre along ``normal``."""
        return float(self.normal @ self.point)

    @cached_property
    def collineation(self) -> np.ndarray:
        """(4, 3) matrix taking homogeneous normalised image points to homogeneous 3-D points.

        The 1984 CMU light-stripe sensor maps image points straight to 3-D with one 4x3
        collineation per light plane. For the ray ``t * (x, y, 1)`` meeting the plane,
        ``t = offset / (normal . (x, y, 1))``, so ``[offset * I3; normal^T]`` does it.
        """
        return np.vstack([self.offset_mm * np.eye(3), self.normal[None, :]])

    def triangulate(self, xy_norm: np.ndarray) -> np.ndarray:
        """Intersect camera rays with this plane.

        Args:
            xy_norm: (N, 2) undistorted normalised image coordinates.

        Returns:
            (N, 3) points in the camera frame, mm. Rays parallel to the plane or meeting
            it behind the camera give NaN rows.
        """
        xy_norm = np.asarray(xy_norm, dtype=np.float64).reshape(-1, 2)
        h = self.collineation
        ph = xy_norm @ h[:, :2].T + h[:, 2]
        w = ph[:, 3:4]
        with np.errstate(divide="ignore", invalid="ignore"):
            p_cam = ph[:, :3] / w
        behind = ~(p_cam[:, 2] > 0)
        p_cam[behind] = np.nan
        return p_cam

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "cylinder": self.beam,
            "normal": self.normal.tolist(),
            "point": self.point.tolist(),
            **({} if self.sheet_mm is None else {"sheet_mm": self.sheet_mm, "sheet_sigma_mm": self.sheet_sigma_mm}),
        }


@dataclass(frozen=True)
class Calibration:
    """A camera and its light planes; the planes keep the file's order."""

    camera: Camera
    planes: tuple[LightPlane, ...]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def beams(self) -> list[str]:
        """Beam labels in the order they first appear among the planes."""
        return list(dict.fromkeys(p.beam for p in self.planes))

    @property
    def predicted_sigma(self) -> dict[str, float] | None:
        """The misalignment's standard deviations the calibration alone leaves (``angle_deg``,
        ``offset_mm``; its ``quality``, written by ``calibrate planes``), or None."""
        q = self.extra.get("quality")
        p = q.get("predicted") if isinstance(q, dict) else None
        return None if p is None else {"angle_deg": float(p["angle_deg"]), "offset_mm": float(p["offset_mm"])}

    def planes_of(self, beam: str) -> list[LightPlane]:
        """The light planes of one beam, in the calibration's order."""
        return [p for p in self.planes if p.beam == beam]

    def to_dict(self) -> dict[str, Any]:
        out = dict(self.extra)
        out.update(
            units="mm",
            camera=self.camera.to_dict(),
            planes=[p.to_dict() for p in self.planes],
        )
        return out

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        """Read and validate a calibration file.

        Raises:
            CalibrationError: the file is missing, not JSON, or a field is wrong; the
                message names the file and the field.
        """
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise CalibrationError(f"{path}: cannot read calibration file: {exc.strerror}") from exc
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path}: not valid JSON: {exc}") from exc
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "calibration") -> "Calibration":
        """Validate a parsed calibration document; see the module docstring for the format."""

        def fail(where: str, what: str) -> CalibrationError:
            return CalibrationError(f"{source}: field '{where}': {what}")

        if not isinstance(data, dict):
            raise CalibrationError(f"{source}: expected a JSON object at the top level")
        if data.get("units", "mm") != "mm":
            raise fail("units", f"expected \"mm\", got {data.get('units')!r}")
        camera = camera_from_dict(data, source=source)

        raw_planes = data.get("planes")
        if not isinstance(raw_planes, list) or not raw_planes:
            raise fail("planes", "expected a non-empty list of light planes")
        planes = []
        for i, raw in enumerate(raw_planes):
            where = f"planes[{i}]"
            if not isinstance(raw, dict):
                raise fail(where, "expected an object")
            name, beam = raw.get("name"), raw.get("cylinder")
            if not isinstance(name, str) or not name:
                raise fail(f"{where}.name", "expected a non-empty string")
            if not isinstance(beam, str) or not beam:
                raise fail(f"{where}.beam", "expected a non-empty string (the beam's label)")
            normal = _array(raw.get("normal"), (3,), lambda m: fail(f"{where}.normal", m))
            norm = float(np.linalg.norm(normal))
            if not norm > 1e-9:
                raise fail(f"{where}.normal", "must not be the zero vector")
            point = _array(raw.get("point"), (3,), lambda m: fail(f"{where}.point", m))
            sheet = {}
            for key in ("sheet_mm", "sheet_sigma_mm"):
                if key in raw:
                    v = raw[key]
                    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                        raise fail(f"{where}.{key}", f"expected a finite number of mm, 0 or more, got {v!r}")
                    sheet[key] = float(v)
            if "sheet_sigma_mm" in sheet and "sheet_mm" not in sheet:
                raise fail(f"{where}.sheet_sigma_mm", "given without sheet_mm")
            plane = LightPlane(name, beam, normal / norm, point, **sheet)
            if abs(plane.offset_mm) < 1e-6:
                raise fail(where, "the plane passes through the camera centre; it cannot be triangulated")
            planes.append(plane)
        names = [p.name for p in planes]
        for name in names:
            if names.count(name) > 1:
                raise fail("planes", f"plane name {name!r} appears more than once")
        extra = {k: v for k, v in data.items() if k not in ("units", "camera", "planes")}
        predicted = extra.get("quality", {}).get("predicted") if isinstance(extra.get("quality"), dict) else None
        if predicted is not None:
            for key in ("angle_deg", "offset_mm"):
                value = predicted.get(key) if isinstance(predicted, dict) else None
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
                    raise fail(f"quality.predicted.{key}", f"expected a finite number >= 0, got {value!r}")
        return cls(camera, tuple(planes), extra)


def camera_from_dict(data: Any, *, source: str = "calibration") -> Camera:
    """The ``camera`` part of a calibration document (all a camera file holds).

    Raises:
        CalibrationError: naming the field at fault.
    """

    def fail(where: str, what: str) -> CalibrationError:
        return CalibrationError(f"{source}: field '{where}': {what}")

    cam = data.get("camera") if isinstance(data, dict) else None
    if not isinstance(cam, dict):
        raise fail("camera", "missing or not an object")
    width = _positive_int(cam.get("width"), lambda m: fail("camera.width", m))
    height = _positive_int(cam.get("height"), lambda m: fail("camera.height", m))
    matrix = _array(cam.get("matrix"), (3, 3), lambda m: fail("camera.matrix", m))
    fx, fy = matrix[0, 0], matrix[1, 1]
    if not (fx > 0 and fy > 0) or matrix[0, 1] != 0 or matrix[1, 0] != 0 or matrix[2].tolist() != [0, 0, 1]:
        raise fail("camera.matrix", "expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    distortion = _array(cam.get("distortion"), (5,), lambda m: fail("camera.distortion", m))
    return Camera(width, height, matrix, distortion)


def _positive_int(value: Any, fail) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise fail(f"expected a positive integer, got {value!r}")
    return value


_CHUNK = 1 << 18  # points undistorted at a time


def _array(value: Any, shape: tuple[int, ...], fail) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise fail(f"expected numbers of shape {list(shape)}, got {value!r}") from None
    if arr.shape != shape:
        raise fail(f"expected shape {list(shape)}, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise fail(f"expected finite numbers, got {value!r}")
    return arr


def _distort_jacobian(x: np.ndarray, y: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(a, b, d)`` of the symmetric Jacobian ``[[a, b], [b, d]]`` of ``_distort`` at ``(x, y)``."""
    k1, k2, p1, p2, k3 = coeffs
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d(radial)/d(r2)
    a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
    b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
    d = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
    return a, b, d


def _distort(x: np.ndarray, y: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's 5-coefficient model on normalised coordinates."""
    k1, k2, p1, p2, k3 = coeffs
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd
