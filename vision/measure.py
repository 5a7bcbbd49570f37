"""One frame to beam axes: stripes, their light planes, triangulation, axis estimation.

``Pipeline(calibration).measure(image, dark)`` is the one way the station, the CLI, the
bench and the tests measure a frame. The orchestrator: images come in through
``vision.images``, stripes from ``vision.stripes`` (joined by ``vision.joining``), their
centring along the beam's generators from ``vision.centring`` (the bounds of their bias from
``vision.bias``), the fit from ``vision.axis``; the result's types are ``vision.results``'
(``to_json()`` is the schema printed by ``trussalign measure``).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from vision.axis import CylinderFit, find_corners, fit_cylinder, stripe_contour
from vision.bias import bias_patterns
from vision.calibration import Calibration
from vision.centring import follow, recentre
from vision.geometry import line_plane_intersection, median, perpendicular_basis, unit
from vision.images import ImageError
from vision.joining import SHORT_PIECE_POINTS, Candidate, join
from vision.results import BeamMeasurement, Measurement, PlaneStripe
from vision.stripes import Stripe, StripeParams, detect_stripes

METHODS = ("fit", "corners")
# How right a beam reported found must be: its direction within this many degrees, its axis
# within this many mm at its light planes.
ACCURACY_DEG, ACCURACY_MM = 0.1, 0.5
# How far a found beam may be off (``expanded``): FOUND_SIGMAS of what its stripes' own
# scatter says (the residuals' covariance) and BIAS_SIGMAS of what the bias patterns no
# residual shows add to it (blur, skew, texture, glints), within the accuracy. The
# scatter's error is normal (the sum of hundreds of points' noise): 2.576, its two-sided
# 99 % quantile, leaves a chance of at most 1 % of a beam at the limit being off by more,
# whatever the shape of its two-dimensional error (one direction alone is the worst case;
# a circular error's chance is 0.13 %). At two sigmas that chance was up to 4.6 %, and
# faint beams were found 0.128 deg and 0.534 mm off at 2.2-2.9 of their sigmas, which
# were right for them (docs/benchmarks-notes.md). A bias pattern is a model's bound, one
# standard deviation of a size it cannot know, not a normal error: two of it, the margin
# it always had.
FOUND_SIGMAS, BIAS_SIGMAS = 2.576, 2.0


def expanded(scatter: float | np.ndarray, total: float | np.ndarray) -> float | np.ndarray:
    """How far a beam's direction (or axis) may be off, from its standard deviations: the
    scatter's alone and the total (the bias patterns' added in quadrature)."""
    bias2 = np.maximum(np.square(total) - np.square(scatter), 0.0)
    return np.sqrt(np.square(FOUND_SIGMAS * np.asarray(scatter)) + BIAS_SIGMAS ** 2 * bias2)


# A point this many robust standard deviations off the fitted cylinder lies on something
# else: a bracket or a finger that the stripe runs on to in line with it in the image. The
# noise alone puts one point in 10^23 there; the fit's robust weights leave it nearly out,
# but the covariance reads the stripe's correlations from every residual.
STRAY_SIGMAS = 10.0


def _points_of(part: PlaneStripe, keep: np.ndarray) -> PlaneStripe:
    """A stripe with only its points ``keep``."""
    return replace(part, points_mm=part.points_mm[keep], centre_px=part.centre_px[keep], weights=part.weights[keep],
                   blur_mm=None if part.blur_mm is None else part.blur_mm[:, keep], skew_mm=part.skew_mm[keep])


def _undistort_each(camera, point_sets: list[np.ndarray]) -> list[np.ndarray]:
    """Undistort several point sets in one call: its cost is per call more than per point."""
    if not point_sets:
        return []
    counts = np.cumsum([len(p) for p in point_sets])[:-1]
    return np.split(camera.undistort(np.concatenate(point_sets)), counts)


# What would make a beam measurable, said with each refusal. A remedy with DARK_FRAME in
# it is one a dark frame may bring (``[camera] background_subtraction = "auto"`` acts on it).
DARK_FRAME = "a dark frame"
TAKE_DARK = f"take {DARK_FRAME} in room light ([camera] background_subtraction, measure --dark)"
GIVE_RADIUS = "give the beams' radius (beam_radius_mm, measure --radius)"
BRIGHTEN = "brighten the stripes (exposure, projector power)"
SCATTER_ALONE = "the stripes' own scatter alone gives"  # a refusal the frame's own data settle


REGION = "[limits] workspace_min_mm, workspace_max_mm; measure --region"


def _middle(combo) -> np.ndarray:
    """A candidate cylinder's middle: the mean of its stripes' circle centres, mm."""
    return np.mean([c.centre_mm for c in combo], axis=0)


def _cylinders(combos) -> str:
    """Candidate cylinders as a refusal names them: radius and middle."""
    return "; ".join(f"radius {np.mean([c.radius_mm for c in combo]):.1f} mm at "
                     f"({', '.join(f'{v:.0f}' for v in _middle(combo))}) mm" for combo in combos)


def other_objects(radius_given: bool) -> str:
    """The remedy for stripes that fell on something else."""
    return "keep other objects (a wall, a bracket, a tube) out of the light planes" + (
        "" if radius_given else f", or {GIVE_RADIUS}")


def surface_remedies(*, radius_given: bool, dark_given: bool) -> str:
    """The remedies for stripes that dirt, texture, glints or faint light left unmeasured:
    each one that this frame did not already have."""
    ways = ["clean the beam", BRIGHTEN]
    if not dark_given:
        ways.append(TAKE_DARK)
    if not radius_given:
        ways.append(GIVE_RADIUS)
    return ", ".join(ways[:-1]) + " or " + ways[-1]


def plausibility(fit: CylinderFit, parts: list[PlaneStripe], radius_mm: float | None, *, max_tilt_deg: float,
                 radius_tolerance: float) -> str | None:
    """Why a fitted beam cannot be the beam of these light planes, or None: the tests a good
    fit to the wrong stripes does not pass (the fit's own residuals are not among them).

    - **Direction**: within ``max_tilt_deg`` of the normal of the beam's light planes (set
      across it); a cylinder along the camera's depth can fit two broken stripes well.
    - **Radius**: every stripe's median distance from the axis within ``radius_tolerance``
      of ``radius_mm`` (given) or of the fitted radius (free): a stripe on a thinner tube
      behind the beam is not on the beam.
    - **Side**: every stripe on the half of the cylinder that faces the camera, and where
      the axis crosses its light plane (within the radius of it).

    Args:
        fit: The cylinder fitted to the stripes' points (camera frame, mm).
        parts: The stripes, one per light plane of the beam.
        radius_mm: The beams' radius when given.

    Returns:
        The test that failed and by how much, or None.
    """
    d = fit.direction
    normal = np.sum([p.plane.normal * np.sign(p.plane.normal @ parts[0].plane.normal) for p in parts], axis=0)
    tilt = math.degrees(math.acos(min(1.0, abs(float(d @ normal)) / float(np.linalg.norm(normal)))))
    if tilt > max_tilt_deg:
        return (f"implausible direction: {tilt:.1f} deg from its light planes' normal (at most {max_tilt_deg:.0f}): "
                f"the stripes fitted are not all this beam's; {other_objects(radius_mm is not None)}")
    radius = radius_mm or fit.radius_mm
    acrosses = [(p.points_mm - fit.point_mm) - np.outer((p.points_mm - fit.point_mm) @ d, d) for p in parts]
    radii = [median(np.linalg.norm(a, axis=1)) for a in acrosses]
    if radius_mm is not None:
        worst = max(range(len(parts)), key=lambda k: abs(radii[k] - radius_mm))
        if abs(radii[worst] - radius_mm) > radius_tolerance * radius_mm:
            return (f"implausible radius: the stripe of plane {parts[worst].plane.name} lies {radii[worst]:.1f} mm "
                    f"from the axis, the beams' radius is {radius_mm:.1f} mm (within {100 * radius_tolerance:.0f} %): "
                    "that stripe is on something else, or the radius given is not the beam's; keep other objects "
                    "out of the light planes, or check the radius (--radius, [station] beam_radius_mm)")
    elif max(radii) > (1 + radius_tolerance) * min(radii):
        lo, hi = int(np.argmin(radii)), int(np.argmax(radii))
        return (f"implausible radius: the stripes of planes {parts[lo].plane.name} and {parts[hi].plane.name} lie "
                f"{radii[lo]:.1f} and {radii[hi]:.1f} mm from the axis (one beam: within {100 * radius_tolerance:.0f} %): "
                f"one is on something else; {other_objects(False)}")
    for p, across in zip(parts, acrosses):
        # The camera (the origin) sees the half of the surface whose normal faces it.
        axis_pt = line_plane_intersection(fit.point_mm, d, p.plane.normal, p.plane.offset_mm)
        to_camera = -axis_pt - float(-axis_pt @ d) * d  # across the axis, towards the camera
        facing = float(np.mean(across @ to_camera > 0))
        if facing < 0.9:
            return (f"implausible side: {100 * (1 - facing):.0f} % of the stripe of plane {p.plane.name} is on the "
                    "far side of the beam from the camera: a reflection or another object's stripe; "
                    f"{TAKE_DARK} (it takes out glints)" + ("" if radius_mm is not None else f", or {GIVE_RADIUS}"))
        centre = p.points_mm.mean(axis=0)
        if float(np.linalg.norm(centre - axis_pt)) > 1.2 * radius:
            return (f"implausible crossing: the axis meets plane {p.plane.name} "
                    f"{float(np.linalg.norm(centre - axis_pt)):.1f} mm from its stripe (radius {radius:.1f} mm): "
                    f"the stripes fitted are not all this beam's; {other_objects(radius_mm is not None)}")
    return None


@dataclass
class Pipeline:
    """The measurement pipeline for one calibration.

    Args:
        calibration: Camera and light planes.
        method: ``"fit"`` (robust cylinder fit, default) or ``"corners"`` (the 1988 method).
        radius_mm: The beams' radius when known; the fit then holds it fixed.
        region_mm: Where the station's beams are: ``(min, max)`` corners of a box in the
            camera frame, mm, that each beam's middle lies in (the station's ``[limits]``
            workspace), or None. A cylinder the stripes fit elsewhere is not one of them: the
            box decides between cylinders, and the beam's measurement says when it did.
        stripe_params: Stripe detector settings.
    """

    calibration: Calibration
    method: str = "fit"
    radius_mm: float | None = None
    region_mm: tuple[np.ndarray, np.ndarray] | None = None
    stripe_params: StripeParams = field(default_factory=StripeParams)
    # Stripes whose cylinder fit leaves an RMS above this fraction of the radius do not
    # belong to one beam (a wrong plane changes the apparent radius by the planes' depth
    # ratio, tens of per cent).
    max_rms_fraction: float = 0.1
    # Plausibility, whatever the fit's residuals say (``plausibility``): a beam's axis
    # within this cone of its light planes' normal (they are set across it), ...
    max_tilt_deg: float = 45.0
    # ... and each stripe at the beam's radius from the axis, within this fraction.
    radius_tolerance: float = 0.1
    # A beam is reported found only when it is right: what it may be off by (``expanded``)
    # within these (accuracy governs; being found comes second). A fit the data cannot
    # support (dirt, texture, faint stripes, glints, a free radius on a short arc) says so
    # instead of giving a number, with what would make it measurable.
    accuracy_deg: float = ACCURACY_DEG
    accuracy_mm: float = ACCURACY_MM

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        if self.radius_mm is not None and not self.radius_mm > 0:
            raise ValueError(f"radius: expected a positive number of mm, got {self.radius_mm!r}")
        if self.region_mm is not None:
            lo, hi = (np.asarray(v, dtype=float) for v in self.region_mm)
            if lo.shape != (3,) or hi.shape != (3,) or not (np.isfinite(lo).all() and np.isfinite(hi).all() and (lo < hi).all()):
                raise ValueError(f"region: expected two corners (x, y, z) of finite mm, the first below the second on "
                                 f"every axis, got {self.region_mm!r}")
            self.region_mm = (lo, hi)
        self._f_px = float(np.sqrt(self.calibration.camera.matrix[0, 0] * self.calibration.camera.matrix[1, 1]))
        self._centring = dict(camera=self.calibration.camera, max_width_px=self.stripe_params.max_width_px)

    def measure(self, image: np.ndarray, dark: np.ndarray | None = None) -> Measurement:
        """Measure every beam of the calibration in one frame.

        Args:
            image: (H, W) uint8 frame with the projectors on, of the calibration's size.
            dark: (H, W) uint8 frame with the projectors off, or None.
        """
        t0 = time.perf_counter()
        cam = self.calibration.camera
        if image.shape != (cam.height, cam.width) or (dark is not None and dark.shape != image.shape):
            raise ImageError(f"frame is {image.shape[1]}x{image.shape[0]}, the camera is {cam.width}x{cam.height}")
        # Straight regions (a wall) are set aside before their centre lines are traced;
        # OpenCV's fixed-point undistortion (hundredths of a pixel) is ample to judge that.
        stripes = detect_stripes(image, dark, self.stripe_params, set_aside=lambda line_px: self._straight(
            cv2.undistortPoints(line_px.reshape(-1, 1, 2), cam.matrix, cam.distortion).reshape(-1, 2)))
        xy = _undistort_each(cam, [s.centre_px if s.traced else s.centre_px[:0] for s in stripes])
        # Curved stripes may be a beam's; short straight ones only a piece of one (a short
        # piece of a shallow arc looks straight), to be joined with others on its curve.
        curved = [i for i, p in enumerate(xy) if stripes[i].traced and not self._straight(p)]
        pieces = [i for i, p in enumerate(xy) if stripes[i].traced and i not in curved and len(p) < SHORT_PIECE_POINTS]
        candidates = self._candidates(curved, pieces, xy, stripes)
        used: set[int] = set()
        results: dict[str, BeamMeasurement] = {}
        labels = self.calibration.beams
        # Beams whose best assignment is clearest go first and claim their stripes.
        pending = list(labels)
        while pending:
            best = None
            for label in pending:
                choice = self._assign(label, candidates, used, dark is not None)
                if best is None or choice[0] < best[0]:
                    best = (choice[0], label, *choice[1:])
            _, label, combo, reason, note = best
            pending.remove(label)
            if combo is None:
                results[label] = BeamMeasurement(label, False, self.method, reason=reason)
                continue
            used.update(i for c in combo for i in c.pieces)
            beam = self._measure_beam(label, combo, stripes, image, dark)
            results[label] = replace(beam, note=note) if note else beam
        elapsed_ms = (time.perf_counter() - t0) * 1000
        return Measurement(tuple(results[label] for label in labels), tuple(stripes), elapsed_ms)

    def _straight(self, xy: np.ndarray) -> bool:
        """Whether a stripe is a straight line in the undistorted image.

        A light plane meets a beam in an ellipse, whose image is a conic that is clearly
        curved unless the camera lies nearly in the light plane (where nothing could be
        triangulated). Straight stripes fall on flat surfaces, such as a wall.

        Straight means both: the points' robust spread across their least-squares line, and
        their bow (the mean offset of the middle half of the points from the outer half:
        half an arc's sagitta), below 0.3 px or 1 % of the length. The spread alone misses a
        short, shallow arc whose coarse centre line (``detect_stripes``' set-aside test,
        quantised to a pixel) is flat but for its ends.

        Args:
            xy: (N, 2) undistorted normalised points, in order along the stripe.
        """
        n = len(xy)
        q = n // 4
        if q == 0:
            return False
        px = xy * self._f_px
        # The least-squares line (the points' principal axis); OpenCV's costs a fifth of numpy's.
        vx, vy, x0, y0 = cv2.fitLine(px.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
        across = (px[:, 1] - y0) * vx - (px[:, 0] - x0) * vy
        tolerance = max(0.3, 0.01 * abs(float((px[-1] - px[0]) @ (vx, vy))))
        # The line passes through the points' centroid: their offsets sum to zero, so the
        # middle's mean offset less the outer half's is the middle's sum times n / (m (n - m)).
        m = n - 2 * q
        bow = float(across[q:n - q].sum()) * n / (m * (n - m))
        spread = 1.4826 * median(np.abs(across - median(across)))
        return spread < tolerance and abs(bow) < tolerance

    def _candidates(self, curved: list[int], pieces: list[int], xy: list[np.ndarray], stripes: list[Stripe]
                    ) -> dict[str, list[Candidate]]:
        """Triangulate stripes on every light plane and fit a circle to each in the plane (Kasa).

        All stripes on all planes at once: one triangulation per plane, and per stripe and
        plane the 3x3 normal equations of ``x^2 + y^2 = 2 cx x + 2 cy y + c``
        (linear in ``cx, cy, c``, in the plane's own coordinates) from sums over its points.

        Returns:
            Per plane name, the stripes that can lie on that plane: their points meet it in
            front of the camera, their circle's centre lies beyond the arc (the camera sees
            the convex side of a beam) and, when the radius is given, the circle's radius is
            within a factor of two of it. Broken stripes joined (``vision.joining.join``) are among them;
            ``pieces`` (and curved stripes that fail those tests alone, too short for them)
            may be parts of a joined one, not candidates alone.
        """
        planes = self.calibration.planes
        out: dict[str, list[Candidate]] = {plane.name: [] for plane in planes}
        indices = curved + pieces
        if not indices:
            return out
        alone_ok = set(curved)
        counts = np.array([len(xy[i]) for i in indices])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rays = np.concatenate([xy[i] for i in indices])
        pts = np.stack([plane.triangulate(rays) for plane in planes])  # (P, N, 3)
        mean = np.add.reduceat(pts, starts, axis=1) / counts[:, None]
        basis = np.array([np.stack(perpendicular_basis(p.normal), axis=1) for p in planes])  # (P, 3, 2)
        ab = np.einsum("pnk,pkj->pnj", pts - np.repeat(mean, counts, axis=1), basis)
        a, b = ab[..., 0], ab[..., 1]
        q = a * a + b * b
        sums = np.add.reduceat(np.stack([a * a, a * b, b * b, a, b, q * a, q * b, q], axis=-1), starts, axis=1)
        saa, sab, sbb, sa, sb, sqa, sqb, sq = np.moveaxis(sums, -1, 0)
        n = np.broadcast_to(counts.astype(float), saa.shape)
        normal = np.stack([np.stack([4 * saa, 4 * sab, 2 * sa], axis=-1),
                           np.stack([4 * sab, 4 * sbb, 2 * sb], axis=-1),
                           np.stack([2 * sa, 2 * sb, n], axis=-1)], axis=-2)
        rhs = np.stack([2 * sqa, 2 * sqb, sq], axis=-1)
        finite = np.isfinite(normal).all(axis=(-2, -1)) & np.isfinite(rhs).all(axis=-1)  # NaN: a ray missed
        sol = np.zeros_like(rhs)
        if finite.any():
            sol[finite] = np.linalg.solve(normal[finite] + 1e-12 * np.eye(3), rhs[finite][..., None])[..., 0]
        cx, cy, c = np.moveaxis(sol, -1, 0)
        r2 = c + cx * cx + cy * cy
        centre = mean + np.einsum("pkj,psj->psk", basis, sol[..., :2])
        for k, plane in enumerate(planes):
            pool = []
            for s, i in enumerate(indices):
                points = pts[k, starts[s]:starts[s] + counts[s]]
                if not (finite[k, s] and r2[k, s] > 0 and (points[:, 2] > 0).all()):
                    continue
                radius = math.sqrt(r2[k, s])
                dist = np.linalg.norm(points - centre[k, s], axis=1) - radius
                cand = Candidate((i,), stripes[i], points, centre[k, s], radius, float(np.sqrt(np.mean(dist * dist))))
                pool.append(cand)
                if i in alone_ok and self._circle_fits(cand):
                    out[plane.name].append(cand)
            joined = [c for c in join(plane, pool, radius_mm=self.radius_mm, radius_tolerance=self.radius_tolerance) if self._circle_fits(c)]
            # A stripe whose pieces join is taken whole: its parts are not candidates apart.
            parts = [set(c.pieces) for c in joined]
            out[plane.name] = [c for c in out[plane.name] + joined
                               if not any(set(c.pieces) < other for other in parts)]
        return out

    def _circle_fits(self, cand: Candidate) -> bool:
        """Whether a stripe's circle in its plane can be a beam's: its centre beyond the arc
        (the camera sees the convex side of a beam) and, when the radius is given, its radius
        within a factor of two of it."""
        mean = cand.points_mm.mean(axis=0)
        if (cand.centre_mm - mean) @ mean <= 0:
            return False
        return self.radius_mm is None or 0.5 * self.radius_mm < cand.radius_mm < 2.0 * self.radius_mm

    def _assign(self, label: str, candidates: dict[str, list[Candidate]], used: set[int], dark_given: bool,
                ) -> tuple[float, tuple[Candidate, ...] | None, str | None]:
        """Choose one stripe per light plane of a beam: the set that best fits one cylinder.

        Args:
            dark_given: Whether the frame came with a dark frame (the refusals' remedies).

        Returns:
            ``(score, candidates, reason, note)``: the RMS of a quick cylinder fit (mm; 0
            when only one set is possible, which the full fit then checks), the chosen
            candidates in plane order and, when the region or the given radius decided, what
            was set aside; or
            ``(inf, None, reason, None)``.
        """
        planes = self.calibration.planes_of(label)
        remedy = surface_remedies(radius_given=self.radius_mm is not None, dark_given=dark_given)
        if len(planes) < 2:
            return math.inf, None, (f"beam {label!r} has {len(planes)} light plane in the calibration; two or more "
                                    "are needed to measure it"), None
        per_plane = []
        for plane in planes:
            cands = [c for c in candidates[plane.name] if used.isdisjoint(c.pieces)]
            if not cands:
                return math.inf, None, (f"stripe of plane {plane.name} not found: is projector {plane.name} on, "
                                        "the beam in its light and in the camera's view, and nothing in front of "
                                        "the stripe or shading it (a gripper, a bracket)?"), None
            per_plane.append(cands)
        combos = [combo for combo in itertools.product(*per_plane)
                  if len({i for c in combo for i in c.pieces}) == sum(len(c.pieces) for c in combo)
                  and max(c.radius_mm for c in combo) <= 1.6 * min(c.radius_mm for c in combo)]
        names = ", ".join(p.name for p in planes)
        if not combos:
            return math.inf, None, f"no stripes on planes {names} that fit one cylinder: {remedy}", None
        note = None
        if self.region_mm is not None:
            lo, hi = self.region_mm
            within = [bool(((lo <= m) & (m <= hi)).all()) for m in map(_middle, combos)]
            inside = [c for c, w in zip(combos, within) if w]
            # Of the sets outside, those that fit a cylinder (the others are no object at all).
            outside = [c for c, w in zip(combos, within) if not w and self._fits(c)]
            if not inside:
                return math.inf, None, (
                    f"no stripes on planes {names} that fit one cylinder in the station's beam region"
                    + (f" (outside it: {_cylinders(outside)})" if outside else "")
                    + f": bring the beam into the region or widen it ({REGION}); {remedy}"), None
            if outside:
                note = f"cylinders outside the station's beam region set aside: {_cylinders(outside)}"
            combos = inside
        if len(combos) == 1:
            return self._unless_beside(names, combos[0], per_plane, dark_given, 0.0, note)
        scored = sorted(((self._quick_rms(c), c) for c in combos), key=lambda sc: sc[0])
        fitting = [(score, c) for score, c in scored if self._fits(c, score)]
        if not fitting:
            return (math.inf, None, f"stripes on planes {names} do not fit one cylinder (rms {scored[0][0]:.2f} mm): "
                    f"{remedy}", None)
        best_score, best = fitting[0]
        # Another set of stripes, none of them the best's, that fits a cylinder as well is
        # another cylinder across the same planes (a thinner tube beside the beam): which
        # one is the beam is a choice the stripes cannot make, so none is made.
        mine = {i for c in best for i in c.pieces}
        rivals = [c for _, c in fitting[1:] if mine.isdisjoint(i for x in c for i in x.pieces)]
        if rivals:
            sets = [best, *rivals]
            # With the radius given it decides where one set alone has it: each of its
            # circles within ``radius_tolerance`` of it (as ``plausibility`` holds the
            # fitted beam to); the others are named as set aside.
            at = [c for c in sets if self.radius_mm is not None
                  and all(abs(x.radius_mm - self.radius_mm) <= self.radius_tolerance * self.radius_mm for x in c)]
            if len(at) != 1:
                return math.inf, None, self._ambiguous(names, sets, dark_given), None
            others = _cylinders([c for c in sets if c is not at[0]])
            aside = f"other cylinders set aside, not of the given radius: {others}"
            note = aside if note is None else f"{note}; {aside}"
            best_score, best = next((score, c) for score, c in fitting if c is at[0])
        return self._unless_beside(names, best, per_plane, dark_given, best_score, note)

    def _unless_beside(self, names: str, best: tuple[Candidate, ...], per_plane: list[list[Candidate]],
                       dark_given: bool, score: float, note: str | None
                       ) -> tuple[float, tuple[Candidate, ...] | None, str | None, str | None]:
        """``_assign``'s answer for the set ``best``, unless, with the radius free, a stripe
        left on one of its planes tells of a larger cylinder beside it: a circle in that
        plane that fits, ``1 + radius_tolerance`` to 2 times ``best``'s radius (the factor
        ``_circle_fits`` allows a given radius), within 2.5 of its radii of ``best``'s
        surface (the reach within which the joining takes pieces for one stripe's). Then
        ``best`` may be a thinner tube in front of or behind the beam that hides or shades
        most of the beam's own stripes (seed 4's stress bench: a tube taken for the beam, 86
        mm off, on every one of 10 noise draws), and the stripes cannot tell which is the
        beam: ambiguous. Larger circles are mostly a glint's or a bolt's pieces (about 4
        times the beam's), smaller ones a finger's or a bolt's, which a thinner stripe set
        does not hide; a bolt's piece can fall within the window too (seed 7: 44.7 mm beside
        the 24.7 mm beam), and that beam is refused as well, its remedy the radius."""
        if self.radius_mm is None:
            mine = {i for c in best for i in c.pieces}
            centres = np.array([c.centre_mm for c in best])
            radius = float(np.mean([c.radius_mm for c in best]))
            axis = unit(centres[-1] - centres[0])
            for cand in (c for cands in per_plane for c in cands if mine.isdisjoint(c.pieces)):
                offset = cand.centre_mm - centres[0]
                clear = float(np.linalg.norm(offset - (offset @ axis) * axis)) - radius - cand.radius_mm
                if ((1 + self.radius_tolerance) * radius < cand.radius_mm < 2.0 * radius
                        and cand.rms_mm <= self.max_rms_fraction * cand.radius_mm and clear < 2.5 * cand.radius_mm):
                    return math.inf, None, self._ambiguous(names, [best, (cand,)], dark_given), None
        return score, best, None, note

    def _ambiguous(self, names: str, combos: list[tuple[Candidate, ...]], dark_given: bool) -> str:
        """The refusal of a beam that more than one cylinder fits: each named, and what would decide."""
        remedy = ("keep the other tube out of the light planes" if self.radius_mm is not None else
                  f"{GIVE_RADIUS}, or keep the other tube out of the light planes")
        remedy += f", or narrow the station's beam region to the beams ({REGION})"
        if not dark_given:  # pieces of a stripe broken up by dirt can make the other set
            remedy += f"; if dirt or texture broke the stripes up, {TAKE_DARK}"
        return f"ambiguous: {len(combos)} cylinders fit the stripes of planes {names} ({_cylinders(combos)}): {remedy}"

    def _fits(self, combo: tuple[Candidate, ...], rms_mm: float | None = None) -> bool:
        """Whether a set of stripes fits one cylinder (``_quick_rms``, unless given)."""
        rms_mm = self._quick_rms(combo) if rms_mm is None else rms_mm
        return rms_mm <= self.max_rms_fraction * (self.radius_mm or float(np.mean([x.radius_mm for x in combo])))

    def _quick_rms(self, combo: tuple[Candidate, ...]) -> float:
        """RMS of a few-step cylinder fit to a subsample of the candidates' points."""
        pts = np.concatenate([c.points_mm[:: max(1, len(c.points_mm) // 24)] for c in combo])
        centres = np.array([c.centre_mm for c in combo])
        direction = centres[-1] - centres[0]
        if not np.linalg.norm(direction) > 0:
            return math.inf
        radius = self.radius_mm or float(np.mean([c.radius_mm for c in combo]))
        fit = fit_cylinder(pts, centres.mean(axis=0), direction, radius,
                           radius_fixed=self.radius_mm is not None, iterations=6)
        return fit.rms_mm if np.isfinite(fit.rms_mm) else math.inf

    def _measure_beam(self, label: str, combo: tuple[Candidate, ...], stripes: list[Stripe],
                      image: np.ndarray, dark: np.ndarray | None) -> BeamMeasurement:
        planes = self.calibration.planes_of(label)
        remedy = surface_remedies(radius_given=self.radius_mm is not None, dark_given=dark is not None)
        if self.method == "corners":
            return self._corners_beam(label, combo, stripes, image, dark)
        parts = [PlaneStripe(plane, c.stripe, c.points_mm, c.stripe.centre_px, None, None)
                 for plane, c in zip(planes, combo)]
        # Start from the line through the stripes' circle centres (each a circle fitted in
        # its light plane, see ``_candidates``).
        r0 = self.radius_mm or float(np.mean([c.radius_mm for c in combo]))
        centres = np.array([c.centre_mm for c in combo])
        d0, p0 = unit(centres[-1] - centres[0]), centres.mean(axis=0)
        fixed = self.radius_mm is not None
        detected = parts
        parts = recentre(parts, p0, d0, image, dark, radius_given=fixed, **self._centring)
        short = next((p for p in parts if len(p.points_mm) < self.stripe_params.min_points), None)
        if short is not None:
            return BeamMeasurement(label, False, self.method, stripes=tuple(parts), reason=(
                f"stripe of plane {short.plane.name} too short to measure ({len(short.points_mm)} points "
                f"once its ends are dropped): something hides it, or the beam is at the edge of the image or of "
                f"the light, or dirt or faint light breaks it up; clear the view of that stripe or bring the beam "
                f"into the middle of the view; {remedy}"))
        fit = self._fit(parts, p0, d0, r0)
        if (fit.rms_mm <= self.max_rms_fraction * fit.radius_mm
                and self._too_uncertain(*self._uncertain_at(fit, planes)[2:])):
            # Too uncertain from the stripes as detected: each followed on along the fitted
            # cylinder, centred anew about its axis and fitted again.
            longer = follow(detected, fit, image, dark, **self._centring)
            if longer is not None:
                grown = recentre(longer, fit.point_mm, fit.direction, image, dark, radius_given=fixed, **self._centring)
                refit = self._fit(grown, fit.point_mm, fit.direction, fit.radius_mm)
                if refit.rms_mm <= self.max_rms_fraction * refit.radius_mm:
                    parts, fit = grown, refit
        parts, fit = self._strays_out(parts, fit)
        if not fit.rms_mm <= self.max_rms_fraction * fit.radius_mm:
            names = ", ".join(p.name for p in planes)
            return BeamMeasurement(label, False, self.method, stripes=tuple(parts), reason=(
                f"stripes on planes {names} do not fit one cylinder (rms {fit.rms_mm:.2f} mm): a stripe on "
                f"something else ({other_objects(fixed)}), or {remedy}"))
        why = plausibility(fit, parts, self.radius_mm, max_tilt_deg=self.max_tilt_deg,
                           radius_tolerance=self.radius_tolerance)
        if why is not None:
            if dark is None and TAKE_DARK not in why:  # texture or dirt bend a lit-only frame's stripes too
                why += f"; if the beam is textured or dirty, {TAKE_DARK}"
            return BeamMeasurement(label, False, self.method, stripes=tuple(parts), reason=why)
        axis_points, at_planes, off_deg, off_mm = self._uncertain_at(fit, planes)
        if self._too_uncertain(off_deg, off_mm):
            why = self._uncertain_why(fit, axis_points, remedy, dark is not None)
            return BeamMeasurement(label, False, self.method, stripes=tuple(parts), fit=fit, reason=(
                f"too uncertain to act on: the direction may be {off_deg:.3f} deg off (at most "
                f"{self.accuracy_deg:g}), the axis {off_mm:.2f} mm at the planes (at most {self.accuracy_mm:g}), "
                f"at {FOUND_SIGMAS:g} sigmas of the stripes' scatter and {BIAS_SIGMAS:g} of their biases: {why}"))
        direction = fit.direction if (axis_points[-1] - axis_points[0]) @ fit.direction >= 0 else -fit.direction
        return BeamMeasurement(
            label, True, self.method, direction=direction, axis_points_mm=axis_points,
            radius_mm=fit.radius_mm, rms_mm=fit.rms_mm, direction_sigma_deg=fit.direction_sigma_deg,
            position_sigma_mm=fit.position_sigma_mm, axis_points_sigma_mm=at_planes, stripes=tuple(parts), fit=fit)

    def _uncertain_at(self, fit: CylinderFit, planes) -> tuple[np.ndarray, np.ndarray, float, float]:
        """Where the fitted axis crosses the light planes, its sigmas there (mm), and how far
        its direction (deg) and those crossings (mm, the larger) may be off (``expanded``)."""
        axis_points = np.array([line_plane_intersection(fit.point_mm, fit.direction, p.normal, p.offset_mm)
                                for p in planes])
        at_planes = fit.sigma_at_mm(axis_points)
        return (axis_points, at_planes, float(expanded(fit.scatter_direction_sigma_deg, fit.direction_sigma_deg)),
                float(np.max(expanded(fit.sigma_at_mm(axis_points, scatter_only=True), at_planes))))

    def _too_uncertain(self, off_deg: float, off_mm: float) -> bool:
        """Whether what a fit may be off by passes the accuracy (``accuracy_deg``, ``accuracy_mm``)."""
        return off_deg > self.accuracy_deg or off_mm > self.accuracy_mm

    def _fit(self, parts: list[PlaneStripe], p0: np.ndarray, d0: np.ndarray, r0: float) -> CylinderFit:
        """The cylinder through the stripes' points, from the axis ``p0, d0`` and radius ``r0``."""
        return fit_cylinder(np.concatenate([p.points_mm for p in parts]), p0, d0, r0,
                            radius_fixed=self.radius_mm is not None, weights=np.concatenate([p.weights for p in parts]),
                            runs=np.repeat(np.arange(len(parts)), [len(p.points_mm) for p in parts]),
                            # Free, the radius takes up a stripe's common offset (the radius and
                            # the depth trade off on an arc seen from the front) and blur's bias
                            # grows many times; given, it stays a bias of its own size.
                            bias_mm=bias_patterns(parts))

    def _strays_out(self, parts: list[PlaneStripe], fit: CylinderFit) -> tuple[list[PlaneStripe], CylinderFit]:
        """The stripes without their points ``STRAY_SIGMAS`` or more off the fitted cylinder
        (each residual in units of its own standard deviation, the scale their MAD's), and
        the cylinder fitted again; as they are where there are none, or where a stripe would
        be left with fewer than ``StripeParams.min_points``."""
        weights = np.concatenate([p.weights for p in parts])
        z = fit.residuals_mm * np.sqrt(weights / np.mean(weights))
        stray = np.abs(z) > STRAY_SIGMAS * 1.4826 * median(np.abs(z))
        if not stray.any():
            return parts, fit
        ends = np.cumsum([len(p.points_mm) for p in parts])[:-1]
        kept = [_points_of(p, ~s) for p, s in zip(parts, np.split(stray, ends))]
        if any(len(p.points_mm) < self.stripe_params.min_points for p in kept):
            return parts, fit
        return kept, self._fit(kept, fit.point_mm, fit.direction, fit.radius_mm)

    def _uncertain_why(self, fit: CylinderFit, axis_points: np.ndarray, remedy: str, dark_given: bool) -> str:
        """Why a fit is too uncertain, and its remedy. Where what the stripes' own scatter
        says (``scatter_covariance``: their residuals, correlations along each stripe
        included) passes the bounds, no model of the surface's biases would let these
        centres say more: brighter stripes would (faint stripes' noise is most of that
        scatter; on a lit-only frame, texture may be, which a dark frame divides out).
        Else what the bias patterns add to it (dirt, texture, glints, blur)."""
        scatter_deg = fit.scatter_direction_sigma_deg
        scatter_mm = float(fit.sigma_at_mm(axis_points, scatter_only=True).max())
        if FOUND_SIGMAS * scatter_deg > self.accuracy_deg or FOUND_SIGMAS * scatter_mm > self.accuracy_mm:
            return (f"{SCATTER_ALONE} {scatter_deg:.3f} deg and {scatter_mm:.2f} mm, so one "
                    f"frame of them cannot: {BRIGHTEN}" + ("" if self.radius_mm is not None else f", or {GIVE_RADIUS}")
                    + ("" if dark_given else f"; if the beam is textured or dirty, {TAKE_DARK}"))
        return f"dirt, texture, glints or blur; {remedy}"

    def _corners_beam(self, label: str, combo: tuple[Candidate, ...], stripes: list[Stripe],
                      image: np.ndarray, dark: np.ndarray | None) -> BeamMeasurement:
        """The 1988 method: each stripe's corner point, triangulated; the line through them."""
        planes = self.calibration.planes_of(label)
        cam = self.calibration.camera
        found = [find_corners(stripe_contour(image, dark, cand.stripe)) for cand in combo]
        centres = [c.centre_px[None, :] if c is not None else np.zeros((0, 2)) for c in found]
        parts = []
        for plane, cand, corners, xy in zip(planes, combo, found, _undistort_each(cam, centres)):
            stripe = cand.stripe
            corner_point = plane.triangulate(xy)[0] if len(xy) else None
            if corner_point is not None and np.isnan(corner_point).any():
                corner_point = None
            parts.append(PlaneStripe(plane, stripe, cand.points_mm, stripe.centre_px, corners, corner_point))
        missing = next((p.plane.name for p in parts if p.corner_point_mm is None), None)
        if missing is not None:
            return BeamMeasurement(label, False, self.method, reason=(
                f"corners of the stripe of plane {missing} not found: the 1988 method needs the whole stripe "
                "and its ends; the fit method does not"),
                                   stripes=tuple(parts))
        pts = np.array([p.corner_point_mm for p in parts])
        # The thesis' radius: half the stripe's end-to-end chord, triangulated.
        halves = []
        for p in parts:
            ends = p.plane.triangulate(cam.undistort(p.corners.pair_midpoints_px))
            halves.append(0.5 * float(np.linalg.norm(ends[1] - ends[0])))
        return BeamMeasurement(
            label, True, self.method, direction=unit(pts[-1] - pts[0]), axis_points_mm=pts,
            radius_mm=float(np.mean(halves)), stripes=tuple(parts))
