"""Candidate stripes of a light plane, and broken stripes joined: pieces of one stripe (dirt,
a scratch, a narrow occluder cut it) whose points lie on one circle in the plane, in turn
along it, become one more candidate."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from vision.calibration import LightPlane
from vision.geometry import median, perpendicular_basis, unit
from vision.stripes import Stripe

# At most this many pieces make one stripe, joined among the longest candidates of a plane,
# and the joined circle's RMS at most this fraction of its radius.
MAX_PIECES = 3
MAX_JOIN_CANDIDATES = 8
SHORT_PIECE_POINTS = 48  # a straight stripe shorter than this may be a piece of a shallow arc
JOIN_RMS_FRACTION = 0.03


@dataclass(frozen=True)
class Candidate:
    """One stripe (or the pieces of one broken stripe, joined) triangulated on one light
    plane, with a circle fitted in that plane."""

    pieces: tuple[int, ...]  # indices of the detected stripes it is made of, in order along it
    stripe: Stripe  # those stripes as one
    points_mm: np.ndarray
    centre_mm: np.ndarray
    radius_mm: float
    rms_mm: float  # of the points about the circle, in the plane


def reversed_stripe(stripe: Stripe) -> Stripe:
    """A stripe with its points in the opposite order."""
    return replace(stripe, centre_px=stripe.centre_px[::-1], normal_px=stripe.normal_px[::-1], peak=stripe.peak[::-1])


def circle(points_mm: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Kasa circle through points in a plane of normal ``normal``: ``(centre_mm, radius_mm,
    rms_mm)``, the RMS of the points' distances from the circle."""
    e1, e2 = perpendicular_basis(normal)
    mean = points_mm.mean(axis=0)
    ab = (points_mm - mean) @ np.stack([e1, e2], axis=1)
    m = np.column_stack([2 * ab, np.ones(len(ab))])
    ok, sol = cv2.solve(m.T @ m, (m.T @ (ab * ab).sum(axis=1))[:, None], flags=cv2.DECOMP_CHOLESKY)
    sol = sol.ravel()
    r = math.sqrt(max(float(sol[2] + sol[0] ** 2 + sol[1] ** 2), 0.0)) if ok else 0.0
    dist = np.linalg.norm(ab - sol[:2], axis=1) - r
    return mean + sol[0] * e1 + sol[1] * e2, r, float(np.sqrt(np.mean(dist * dist)))


def joined(stripes: list[Stripe]) -> Stripe:
    """Pieces of one stripe (in order along it) as one stripe."""
    boxes = np.array([s.bbox for s in stripes])
    return Stripe(np.concatenate([s.centre_px for s in stripes]), np.concatenate([s.normal_px for s in stripes]),
                  np.concatenate([s.peak for s in stripes]),
                  (int(boxes[:, 0].min()), int(boxes[:, 1].min()), int(boxes[:, 2].max()), int(boxes[:, 3].max())),
                  median(np.array([s.width_px for s in stripes])))


def join(plane: LightPlane, cands: list[Candidate], *, radius_mm: float | None, radius_tolerance: float
         ) -> list[Candidate]:
    """Broken stripes joined: pieces (dirt, a scratch, a narrow occluder) whose points lie
    on one circle in this light plane, in turn along it without overlapping, become one
    more candidate (up to ``MAX_PIECES`` pieces; the pieces stay candidates too).

    Two pieces join when the circle through both fits them about as well as each alone
    (RMS at most ``JOIN_RMS_FRACTION`` of the radius and at most twice the worse piece's
    plus a tenth of a millimetre), with a radius within the radius tolerance of the
    given one; free, the joined stripe is judged with the others (``Pipeline._assign``,
    ``plausibility``).
    """
    if len(cands) < 2:
        return []
    singles = sorted(cands, key=lambda c: -len(c.points_mm))[:MAX_JOIN_CANDIDATES]
    seen: set[frozenset[int]] = set()
    joined: list[Candidate] = []
    frontier = singles
    for _ in range(MAX_PIECES - 1):
        grown = []
        for a in frontier:
            for b in singles:
                key = frozenset(a.pieces + b.pieces)
                if b.pieces[0] in a.pieces or key in seen:
                    continue
                seen.add(key)
                c = try_join(plane, a, b, radius_mm=radius_mm, radius_tolerance=radius_tolerance)
                if c is not None:
                    grown.append(c)
        joined += grown
        frontier = grown
    return joined


def try_join(plane: LightPlane, a: Candidate, b: Candidate, *, radius_mm: float | None, radius_tolerance: float
             ) -> Candidate | None:
    """``a`` and ``b`` as one stripe, or None when they are not on one circle in turn."""
    # Pieces of one stripe lie within a beam's width of each other (a stripe of another
    # beam, triangulated on this plane, lies hundreds of millimetres away).
    reach = 2.5 * (radius_mm or max(a.radius_mm, b.radius_mm))
    ends_a, ends_b = a.points_mm[[0, -1]], b.points_mm[[0, -1]]
    if np.min(np.linalg.norm(ends_a[:, None] - ends_b[None], axis=2)) > reach:
        return None
    pts = np.concatenate([a.points_mm, b.points_mm])
    centre, radius, rms = circle(pts, plane.normal)
    if radius_mm is not None and abs(radius - radius_mm) > radius_tolerance * radius_mm:
        return None
    if rms > JOIN_RMS_FRACTION * radius or rms > 2 * max(a.rms_mm, b.rms_mm) + 0.1:
        return None
    # In turn along the circle: the pieces' angular ranges (about the circle's centre,
    # from the direction of their joint middle) do not overlap.
    ref = unit(a.points_mm.mean(axis=0) + b.points_mm.mean(axis=0) - 2 * centre)
    side = np.cross(plane.normal, ref)

    def angles(c: Candidate) -> np.ndarray:
        v = c.points_mm - centre
        return np.arctan2(v @ side, v @ ref)

    ang_a, ang_b = angles(a), angles(b)
    if min(ang_a.max(), ang_b.max()) > max(ang_a.min(), ang_b.min()):
        return None
    order = [(a, ang_a), (b, ang_b)] if ang_a.min() < ang_b.min() else [(b, ang_b), (a, ang_a)]
    # Each piece's points in the order of the angle.
    stripes_in_turn = [c.stripe if ang[-1] >= ang[0] else reversed_stripe(c.stripe) for c, ang in order]
    points_in_turn = [c.points_mm if ang[-1] >= ang[0] else c.points_mm[::-1] for c, ang in order]
    return Candidate(order[0][0].pieces + order[1][0].pieces, joined(stripes_in_turn),
                      np.concatenate(points_in_turn), centre, radius, rms)
