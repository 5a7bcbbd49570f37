"""The benches' rendered scene sets: the 1988 thesis' poses on its rig, the station's rig
in several variants (or a rig made from a calibration file), each frame with the truth it
was rendered from."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.bench.bound import Bound
from vision.calibration import Calibration
from vision.geometry import unit
from vision.render import Beam, Projector, render
from vision.rigs import Rig, misaligned_beam, thesis_direction, thesis_rig
from vision.sensor import Sensor

# The thesis' Table 1 settings (ALPHA, BETA), degrees.
THESIS_POSES_DEG = ((0, 0), (0, -20), (0, 15), (-10, 0), (5, 0), (5, -8), (-10, -10), (-12, 15), (5, 17))


@dataclass(frozen=True)
class Frame:
    """A rendered frame and the truth it was rendered from."""

    set_name: str
    variant: str
    rig: Rig
    beams: tuple[Beam, ...]
    image: np.ndarray
    dark: np.ndarray | None
    # Each beam's information bound (``app.bench.bound``), radius given (True) and free, where
    # the set computes it.
    bounds: dict[str, dict[bool, Bound]] | None = None


def thesis_frames(rng: np.random.Generator) -> list[Frame]:
    rig = thesis_rig()
    frames = []
    for alpha, beta in THESIS_POSES_DEG:
        beams = (rig.beam("L", direction=thesis_direction(alpha, beta)),)
        frames.append(Frame("thesis", f"A{alpha:+d} B{beta:+d}", rig, beams, render(rig.scene(beams), rng), None))
    return frames


STATION_VARIANTS = (
    # name, wall behind the beams, ambient radiance, dark frame given
    ("plain", False, None, False),
    ("wall", True, None, False),
    ("ambient+dark", False, 0.45, True),
    ("wall+ambient+dark", True, 0.45, True),
)


def station_frames(rig: Rig, rng: np.random.Generator, poses: int, *, set_name: str = "station",
                   variants=STATION_VARIANTS, max_tilt_deg: float = 5.0, max_shift_mm: float = 15.0) -> list[Frame]:
    """Random misalignments: each beam tilted up to ``max_tilt_deg`` and shifted up to
    ``max_shift_mm`` on each perpendicular axis, so the two beams differ by up to twice that."""
    frames = []
    labels = list(rig.nominal)
    for name, wall, ambient, dark in variants:
        for _ in range(poses):
            beams = tuple(misaligned_beam(rig, lab, rng, max_tilt_deg=max_tilt_deg, max_shift_mm=max_shift_mm)
                          for lab in labels)
            scene = rig.scene(beams, wall=wall, ambient=ambient)
            image = render(scene, rng)
            dark_img = render(scene, rng, lit=frozenset()) if dark else None
            frames.append(Frame(set_name, name, rig, beams, image, dark_img))
    return frames


def rig_from_calibration(cal: Calibration, *, radius_mm: float = 25.0) -> Rig:
    """A rig that poses one beam across each beam's light planes of a calibration.

    Each beam's nominal axis runs along its planes' mean normal, through the ray of the
    image centre, at the nearest distance (plus 15 %) where every crossing of the axis
    with its planes is seen in the middle 70 % of the image; each projector sits in its
    plane, toward the camera from where the axis crosses it.
    """
    cam = cal.camera
    centre_ray = np.append(cam.undistort(np.array([[cam.width / 2, cam.height / 2]]))[0], 1.0)
    centre_ray = unit(centre_ray)
    projectors, labels, nominal = [], [], {}
    for label in cal.beams:
        planes = cal.planes_of(label)
        n = unit(np.sum([p.normal * np.sign(p.normal @ planes[0].normal) for p in planes], axis=0))

        def pose(distance_mm: float) -> tuple[np.ndarray, np.ndarray]:
            x0 = centre_ray * distance_mm
            mid = np.mean([p.offset_mm / (p.normal @ n) for p in planes])  # mean crossing along n
            x0 = x0 + (mid - n @ x0) * n
            crossings = np.array([x0 + (p.offset_mm - p.normal @ x0) / (p.normal @ n) * n for p in planes])
            return x0, crossings

        for distance in np.geomspace(50.0, 20000.0, 400):
            x0, crossings = pose(distance)
            if (crossings[:, 2] > 0).all():
                uv = cam.project(crossings)
                inside = (np.abs(uv[:, 0] / cam.width - 0.5) < 0.35) & (np.abs(uv[:, 1] / cam.height - 0.5) < 0.35)
                if inside.all():
                    break
        else:
            raise ValueError(f"beam {label!r}: no distance where its light planes' crossings are in view")
        x0, crossings = pose(1.15 * distance)
        nominal[label] = (x0, n)
        for p, crossing in zip(planes, crossings):
            toward = -crossing - ((-crossing) @ p.normal) * p.normal
            projectors.append(Projector(p.name, crossing + 0.6 * toward, p.normal, thickness_mm=1.0, edge_mm=0.4))
            labels.append(label)
    span = max(np.ptp([p.offset_mm for p in cal.planes_of(lab)]) for lab in cal.beams)
    return Rig(
        name="calibration", camera=cam, projectors=tuple(projectors), labels=tuple(labels),
        beam_radius_mm=radius_mm, beam_length_mm=float(span) + 200.0, nominal=nominal,
        sensor=Sensor(), ambient=0.08, wall=None,
    )
