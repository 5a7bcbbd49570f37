"""The synthetic renderer: finite cylinders lit by light slabs, seen by a distorting camera.

One renderer serves the bench, the tests and the simulated station. It renders a frame
from a ``Scene`` and nothing else; the measurement pipeline never reads a scene's truth.

Model: rays are cast through ``supersample x supersample`` points of each pixel (the
anti-aliasing) after inverting the lens distortion; a checkerboard's squares are
box-filtered over each sample's footprint, so that its edges are integrated over the pixel
as a sensor does. Surfaces are solid cylinders with flat end caps and an optional flat
wall; a beam's ``Surface`` may add texture, dirt and a specular (Blinn-Phong) term to its
diffuse reflectance. Each projector emits a slab of light about its plane with a flat top
of ``thickness_mm`` and soft (logistic) edges; irradiance goes with the cosine of
incidence, and any beam between a point and the projector casts a shadow. Room lamps
(``Lamp``) light everything, projectors on or off, without shadows. Ambient light is
uniform with a mild view-dependent term so that the beams keep their shape on screen.
The lens and the sensor (``vision.sensor``: ``Optics``, ``Sensor``) then blur, vignette,
expose, add noise, quantise and store the frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from statistics import NormalDist

import cv2
import numpy as np

from vision.calibration import Camera
from vision.geometry import perpendicular_basis, unit
from vision.calibration.targets import Target
from vision.sensor import Optics, Sensor, apply_optics, expose, store


@dataclass(frozen=True)
class Surface:
    """How a beam's surface departs from clean, matte paint: texture, dirt and shine.

    The patterns are smooth random fields on the unrolled surface (along the axis by round
    it), reproducible from ``seed``.

    Attributes:
        texture: Standard deviation of the multiplicative albedo noise (0.3: about 30 %).
        texture_mm: Feature size of the texture.
        dirt: Fraction of the surface under dark blotches.
        dirt_mm: Feature size of the blotches.
        dirt_albedo: Albedo factor under a blotch (0.1: nearly black).
        specular: Specular reflectance (Blinn-Phong) for projectors and lamps; 0 is matte.
        shininess: Blinn-Phong exponent (larger: a narrower highlight).
        seed: Seed of the patterns.
    """

    texture: float = 0.0
    texture_mm: float = 2.0
    dirt: float = 0.0
    dirt_mm: float = 5.0
    dirt_albedo: float = 0.1
    specular: float = 0.0
    shininess: float = 80.0
    seed: int = 0


@dataclass(frozen=True)
class Beam:
    """A solid cylinder.

    Attributes:
        label: The beam's label, e.g. ``"L"``.
        centre_mm: (3,) midpoint of the beam's axis, camera frame.
        direction: (3,) unit direction of the axis, camera frame.
        radius_mm: Radius.
        length_mm: Length along the axis.
        albedo: Diffuse reflectance in [0, 1].
        surface: Texture, dirt and shine; None for clean matte paint.
    """

    label: str
    centre_mm: np.ndarray
    direction: np.ndarray
    radius_mm: float
    length_mm: float
    albedo: float = 0.8
    surface: Surface | None = None


@dataclass(frozen=True)
class Projector:
    """A light-stripe projector: a slab of light about the plane through ``position_mm``.

    Attributes:
        name: The light plane's name, e.g. ``"L1"``.
        position_mm: (3,) the projector's centre, camera frame; the light leaves from here.
        normal: (3,) unit normal of the light plane.
        thickness_mm: Width of the slab's flat top.
        edge_mm: Softness of the slab's edges (logistic scale).
        power: Radiance of a white surface facing the projector in the slab's middle,
            as a fraction of the sensor's full scale.
    """

    name: str
    position_mm: np.ndarray
    normal: np.ndarray
    thickness_mm: float = 1.0
    edge_mm: float = 0.4
    power: float = 0.8

    @property
    def sheet_sd_mm(self) -> float:
        """The standard deviation of the slab's light across its plane, mm: the flat top with
        logistic edges is a box of ``thickness_mm`` convolved with a logistic of scale
        ``edge_mm`` (while the top is several edges wide), variance ``T^2/12 + pi^2 e^2/3``."""
        return float(np.sqrt(self.thickness_mm ** 2 / 12 + np.pi ** 2 * self.edge_mm ** 2 / 3))


@dataclass(frozen=True)
class Lamp:
    """A room light: a point source that lights every surface it faces (no shadows).

    Attributes:
        position_mm: (3,) where it is, camera frame.
        power: Radiance of a white surface facing it, as a fraction of full scale.
    """

    position_mm: np.ndarray
    power: float = 0.3


@dataclass(frozen=True)
class Wall:
    """A flat diffuse surface behind the beams (``normal`` points toward the camera)."""

    point_mm: np.ndarray
    normal: np.ndarray
    albedo: float = 0.6


@dataclass(frozen=True)
class Board:
    """A flat calibration target: a checkerboard of ``(cols + 1) x (rows + 1)`` squares
    (``cols x rows`` inner corners, as OpenCV counts them) with a white margin.

    Attributes:
        R: (3, 3) rotation, camera frame from board frame (board x, board y, normal).
        t: (3,) the checker area's outer corner (board origin), camera frame, mm.
        cols, rows: Inner corners along board x and y.
        square_mm: Side of a square.
        margin_mm: White border around the checker area.
        texture: Optional (H, W) darkness (0 white, 1 black) covering the checker area, row
            0 at board y = 0, in place of the plain checker: a ChArUco board's printout.
        circles: ``symmetric`` or ``asymmetric``: a grid of black circles of
            ``circle_radius_mm`` in place of the checker (``cols x rows`` circles, the
            layout of ``vision.calibration.targets.Target``, ``square_mm`` its spacing).
    """

    R: np.ndarray
    t: np.ndarray
    cols: int
    rows: int
    square_mm: float
    margin_mm: float = 20.0
    white: float = 0.85
    black: float = 0.06
    texture: np.ndarray | None = None
    circles: str | None = None
    circle_radius_mm: float = 0.0

    def target(self) -> Target:
        """The target's layout (its points, its area)."""
        return Target(self.circles or "checkerboard", self.cols, self.rows, self.square_mm)


@dataclass(frozen=True)
class Scene:
    """Everything the renderer needs to form one frame."""

    camera: Camera
    beams: tuple[Beam, ...]
    projectors: tuple[Projector, ...]
    wall: Wall | None = None
    ambient: float = 0.08
    sensor: Sensor = field(default_factory=Sensor)
    board: Board | None = None
    lamps: tuple[Lamp, ...] = ()
    optics: Optics = field(default_factory=Optics)


_RAY_CACHE: dict[tuple, np.ndarray] = {}


def camera_rays(camera: Camera, supersample: int) -> np.ndarray:
    """Unit-free ray directions ``(x, y, 1)`` through the sub-pixel sample points.

    Returns:
        (H * s, W * s, 3) float64 array for ``s = supersample``; sample ``(i, j)`` of pixel
        ``(u, v)`` is at row ``v * s + i``, column ``u * s + j``. Cached per camera.
    """
    key = (camera.width, camera.height, camera.matrix.tobytes(), camera.distortion.tobytes(), supersample)
    rays = _RAY_CACHE.get(key)
    if rays is None:
        s = supersample
        offsets = (np.arange(s) + 0.5) / s - 0.5
        us = (np.arange(camera.width)[:, None] + offsets[None, :]).ravel()
        vs = (np.arange(camera.height)[:, None] + offsets[None, :]).ravel()
        uu, vv = np.meshgrid(us, vs)
        xy = camera.undistort(np.stack([uu.ravel(), vv.ravel()], axis=1))
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1).reshape(len(vs), len(us), 3)
        if len(_RAY_CACHE) > 4:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = rays
    return rays


def hit_beam(beam: Beam, origin: np.ndarray, rays: np.ndarray, t_max: np.ndarray) -> np.ndarray:
    """Nearest positive ray parameter where each ray meets the solid beam (inf: miss).

    Rays are ``origin + t * rays``; ``t_max`` bounds the search (e.g. 1 for shadow segments).
    """
    a = unit(beam.direction)
    o = np.atleast_2d(origin - beam.centre_mm)  # (1, 3) or (N, 3): one origin or one per ray
    o_a = o @ a
    o_perp = o - o_a[:, None] * a
    w_a = rays @ a
    a_q = np.einsum("ij,ij->i", rays, rays) - w_a * w_a
    b_q = 2 * np.sum(rays * o_perp, axis=1) if len(o) > 1 else 2 * (rays @ o_perp[0])
    c_q = np.sum(o_perp * o_perp, axis=1) - beam.radius_mm**2
    half = beam.length_mm / 2
    t_best = np.full(len(rays), np.inf)
    disc = b_q * b_q - 4 * a_q * c_q
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b_q - np.sqrt(disc)) / (2 * a_q)
        s_side = o_a + t_side * w_a
        ok = (disc > 0) & (t_side > 1e-9) & (np.abs(s_side) <= half) & (t_side < t_max)
        t_best = np.where(ok, t_side, t_best)
        for sign in (-1.0, 1.0):
            t_cap = (sign * half - o_a) / w_a
            rho2 = c_q + beam.radius_mm**2 + t_cap * b_q + t_cap * t_cap * a_q
            ok = (t_cap > 1e-9) & (rho2 <= beam.radius_mm**2) & (t_cap < t_best) & (t_cap < t_max)
            t_best = np.where(ok, t_cap, t_best)
    return t_best


def _image_box(beam: Beam, camera: Camera, s: int) -> tuple[int, int, int, int]:
    """Rows and columns ``(y0, y1, x0, x1)`` of the ray grid that may see ``beam``."""
    a = unit(beam.direction)
    e1, e2 = np.linalg.svd(np.eye(3) - np.outer(a, a))[0][:, :2].T
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2) * beam.radius_mm * 1.05
    along = np.linspace(-0.5, 0.5, 17)[:, None] * beam.length_mm * a
    hull = (beam.centre_mm + along[:, None, :] + ring[None, :, :]).reshape(-1, 3)
    full = (0, camera.height * s, 0, camera.width * s)
    if not (hull[:, 2] > 1e-3).all():
        return full
    uv = camera.project(hull)
    if not np.isfinite(uv).all():
        return full
    pad = 3
    x0 = int(np.clip(np.floor(uv[:, 0].min()) - pad, 0, camera.width)) * s
    x1 = int(np.clip(np.ceil(uv[:, 0].max()) + pad, 0, camera.width)) * s
    y0 = int(np.clip(np.floor(uv[:, 1].min()) - pad, 0, camera.height)) * s
    y1 = int(np.clip(np.ceil(uv[:, 1].max()) + pad, 0, camera.height)) * s
    return y0, max(y0, y1), x0, max(x0, x1)


def _beam_normals(beam: Beam, p: np.ndarray) -> np.ndarray:
    """Outward unit normals at surface points ``p`` (N, 3) of ``beam`` (side or caps)."""
    a = unit(beam.direction)
    v = p - beam.centre_mm
    s = v @ a
    q = v - s[:, None] * a
    rho = np.linalg.norm(q, axis=1)
    on_cap = np.abs(np.abs(s) - beam.length_mm / 2) < 1e-6 * max(1.0, beam.length_mm) + 1e-6
    on_cap &= rho < beam.radius_mm * (1 - 1e-9)
    normals = q / np.maximum(rho, 1e-12)[:, None]
    normals[on_cap] = np.sign(s[on_cap])[:, None] * a
    return normals


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """A smooth random field of unit standard deviation on a grid, periodic in both axes
    (so that it closes round the beam): white noise smoothed over about one cell."""
    noise = rng.standard_normal(shape).astype(np.float32)
    tiled = np.tile(noise, (3, 3))
    smooth = cv2.GaussianBlur(tiled, (0, 0), 1.0)[shape[0]:2 * shape[0], shape[1]:2 * shape[1]]
    return smooth / max(float(smooth.std()), 1e-6)


def _remap_at(grid: np.ndarray, x: np.ndarray, y: np.ndarray, border: int, value: float = 0.0) -> np.ndarray:
    """Bilinear samples of ``grid`` at the points (x, y), in cells (x along its columns)."""
    n = len(x)
    if n == 0:
        return np.zeros(0, grid.dtype)
    cols = 1024  # remap wants a two-dimensional map of moderate width
    padded = np.zeros((-(-n // cols) * cols, 2), np.float32)
    padded[:n, 0], padded[:n, 1] = x, y
    maps = padded.reshape(-1, cols, 2)
    return cv2.remap(grid, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=border,
                     borderValue=value).ravel()[:n]


def surface_albedo(beam: Beam, p: np.ndarray) -> np.ndarray:
    """The beam's diffuse reflectance at surface points ``p`` (N, 3): its albedo times the
    texture and the dirt of its ``Surface`` at the points' place on the unrolled surface."""
    albedo = np.full(len(p), beam.albedo)
    sf = beam.surface
    if sf is None or (sf.texture <= 0 and sf.dirt <= 0):
        return albedo
    a = unit(beam.direction)
    e1, e2 = perpendicular_basis(a)
    v = p - beam.centre_mm
    along = v @ a + beam.length_mm / 2
    round_mm = np.arctan2(v @ e2, v @ e1) * beam.radius_mm  # arc length round the beam
    rng = np.random.default_rng(sf.seed)
    circumference = 2 * np.pi * beam.radius_mm
    for kind, size in (("texture", sf.texture_mm), ("dirt", sf.dirt_mm)):
        amount = getattr(sf, kind)
        shape = (max(4, int(round(circumference / size))), max(4, int(np.ceil(beam.length_mm / size)) + 1))
        grid = _smooth_field(rng, shape)
        if amount <= 0:
            continue
        cell_round = circumference / shape[0]
        value = _remap_at(grid, np.mod(along / size, shape[1]), np.mod(round_mm / cell_round, shape[0]),
                          cv2.BORDER_WRAP)
        if kind == "texture":
            albedo *= np.clip(1 + amount * value, 0.05, 2.0)
        else:
            # Blotches where the field exceeds the level that this fraction of it exceeds,
            # with soft edges.
            level = NormalDist().inv_cdf(1 - min(max(amount, 1e-6), 1 - 1e-6))
            cover = np.clip((value - level) / 0.2 + 0.5, 0, 1)
            albedo *= 1 - cover * (1 - sf.dirt_albedo)
    return albedo


def _box_filtered(x: np.ndarray, width: np.ndarray, period: float) -> np.ndarray:
    """The square wave +1 on [0, period/2), -1 on [period/2, period), averaged over
    [x - width/2, x + width/2] (through its integral, a triangle wave)."""
    def integral(z):
        u = np.mod(z, period)
        half = period / 2
        return np.where(u < half, u, period - u) - half / 2
    w = np.maximum(width, 1e-9)
    return (integral(x + w / 2) - integral(x - w / 2)) / w


def _box_filtered_step(x: np.ndarray, width: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The indicator of [lo, hi] averaged over [x - width/2, x + width/2]."""
    w = np.maximum(width, 1e-9)
    return np.clip((np.minimum(x + w / 2, hi) - np.maximum(x - w / 2, lo)) / w, 0, 1)


def _texture_darkness(b: Board, xy_mm: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """A textured board's darkness at the samples: its ``texture`` (smoothed by
    ``_smoothed_texture``) interpolated (white outside the checker area)."""
    uv = xy_mm * (texture.shape[1] / ((b.cols + 1) * b.square_mm)) - 0.5
    return _remap_at(texture, uv[:, 0], uv[:, 1], cv2.BORDER_CONSTANT, 0.0)


def _circle_darkness(b: Board, xy_mm: np.ndarray, extent_mm: np.ndarray) -> np.ndarray:
    """A circle grid's darkness at the samples: the fraction of each footprint inside the
    nearest circle, as a linear ramp across the footprint's width (the box filter of a
    straight edge, which a circle's edge is on the scale of a sample)."""
    from scipy.spatial import cKDTree  # here: a quarter second to load, for circle grids alone

    nearest = cKDTree(b.target().points()[:, :2]).query(xy_mm)[0]
    width = np.maximum(np.hypot(extent_mm[:, 0], extent_mm[:, 1]) / np.sqrt(2), 1e-6)
    return np.clip((b.circle_radius_mm - nearest) / width + 0.5, 0.0, 1.0)


def _smoothed_texture(b: Board | None, grid: np.ndarray) -> np.ndarray | None:
    """A textured board's texture smoothed to the samples' footprint (half its median, read
    on every 8th row and column of the ray grid where it meets the board, the same for every
    band of rows); ``None`` for any other board."""
    if b is None or b.texture is None:
        return None
    tex = b.texture.astype(np.float32)
    h, w = grid.shape[:2]
    rows, cols = np.meshgrid(np.arange(0, h, 8), np.arange(0, w, 8), indexing="ij")
    flat = (rows * w + cols).ravel()
    with np.errstate(divide="ignore", invalid="ignore"):
        local = _on_board(b, grid.reshape(-1, 3)[flat])
    width, height = b.target().size_mm()
    on = np.isfinite(local).all(axis=1) & (local[:, 0] > 0) & (local[:, 0] < width) & \
        (local[:, 1] > 0) & (local[:, 1] < height)
    if not on.any():
        return tex
    extent = _footprint(b, grid, flat[on], local[on])
    sigma_px = 0.5 * float(np.median(extent)) * tex.shape[1] / ((b.cols + 1) * b.square_mm)
    return cv2.GaussianBlur(tex, (0, 0), sigma_px) if sigma_px > 0.3 else tex


def _on_board(b: Board, rays: np.ndarray) -> np.ndarray:
    """Board-frame points where ``rays`` (N, 3) from the camera meet the board's plane:
    ``(rays t - b.t) R``, as ``(rays R) t - b.t R``, the board's normal ``R[:, 2]`` giving
    ``t``'s denominator as the product's third column. The product is OpenCV's (numpy's
    matmul of an (N, 3) by a 3 x 3 takes six times as long)."""
    if not len(rays):
        return np.zeros((0, 3))
    local = cv2.transform(np.ascontiguousarray(rays, dtype=np.float64).reshape(-1, 1, 3), b.R.T).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):  # rays along the board: no hit
        local *= (b.R[:, 2] @ b.t / local[:, 2])[:, None]
    return local - b.t @ b.R


def _footprint(b: Board, grid: np.ndarray, flat: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Board-frame extent (N, 2) of the step to the next sample along each image axis, for
    the ray-grid samples ``flat`` (flat indices) at board-frame points ``local``."""
    h, w = grid.shape[:2]
    rays = grid.reshape(-1, 3)
    row, col = np.divmod(flat, w)
    step_u = _on_board(b, rays[row * w + np.minimum(col + 1, w - 1)]) - local
    step_v = _on_board(b, rays[np.minimum(row + 1, h - 1) * w + col]) - local
    return np.abs(step_u[:, :2]) + np.abs(step_v[:, :2])


def _board_darkness(b: Board, grid: np.ndarray, flat: np.ndarray, texture: np.ndarray | None) -> np.ndarray:
    """Fraction of each sample's footprint on the board's black squares (0 white, 1 black).

    The checker is box-filtered over the sample's footprint on the board (the board-frame
    extent of the step to the next sample along each image axis), so that a pixel's samples
    together integrate its area, as a sensor does, rather than point-sampling the edges
    (which biases the corners by up to a quarter of the sample spacing)."""
    local = _on_board(b, grid.reshape(-1, 3)[flat])
    extent = _footprint(b, grid, flat, local)  # footprint's board-frame box
    if texture is not None:
        return _texture_darkness(b, local[:, :2], texture)
    if b.circles is not None:
        return _circle_darkness(b, local[:, :2], extent)
    q = 2 * b.square_mm
    fx = _box_filtered(local[:, 0], extent[:, 0], q)
    fy = _box_filtered(local[:, 1], extent[:, 1], q)
    inside = (_box_filtered_step(local[:, 0], extent[:, 0], 0, (b.cols + 1) * b.square_mm)
              * _box_filtered_step(local[:, 1], extent[:, 1], 0, (b.rows + 1) * b.square_mm))
    return inside * (1 + fx * fy) / 2


def render_radiance(scene: Scene, lit: frozenset[str] | None = None) -> np.ndarray:
    """Noise-free image of the scene, anti-aliased, before saturation.

    Args:
        scene: What to render.
        lit: Names of the projectors switched on; ``None`` means all of them.

    Returns:
        (H, W) float32 radiance as a fraction of the sensor's full scale.
    """
    cam, s = scene.camera, scene.sensor.supersample
    grid = camera_rays(cam, s)
    texture = _smoothed_texture(scene.board, grid)
    boxes = [_image_box(beam, cam, s) for beam in scene.beams]
    radiance = np.empty(grid.shape[:2])
    # In bands of rows: temporaries of a few megabytes, which the allocator reuses, where
    # whole-image ones (hundreds of megabytes per render) cost a page fault per page.
    for r0 in range(0, grid.shape[0], _BAND):
        r1 = min(r0 + _BAND, grid.shape[0])
        radiance[r0:r1] = _radiance_band(scene, lit, grid, r0, r1, boxes, texture).reshape(r1 - r0, -1)
    h, w = cam.height, cam.width
    return apply_optics(radiance.reshape(h, s, w, s).mean(axis=(1, 3)).astype(np.float32), scene.optics)


_BAND = 48  # ray-grid rows rendered at a time


def _radiance_band(scene: Scene, lit: frozenset[str] | None, grid: np.ndarray, r0: int, r1: int,
                   boxes: list[tuple[int, int, int, int]], texture: np.ndarray | None) -> np.ndarray:
    """Radiance of the ray-grid rows ``r0:r1`` (flattened), as ``render_radiance``."""
    band = grid[r0:r1]
    rays = band.reshape(-1, 3)
    origin = np.zeros(3)
    t_hit = np.full(band.shape[:2], np.inf)
    hit_id = np.full(band.shape[:2], -1, dtype=np.int32)
    for i, (beam, (y0, y1, x0, x1)) in enumerate(zip(scene.beams, boxes)):
        # Only the rays within the beam's image bounding box can meet it.
        y0, y1 = max(y0, r0) - r0, max(min(y1, r1), r0) - r0
        if y1 <= y0 or x1 <= x0:
            continue
        block = band[y0:y1, x0:x1].reshape(-1, 3)
        t = hit_beam(beam, origin, block, np.full(len(block), np.inf)).reshape(y1 - y0, x1 - x0)
        sub_t, sub_id = t_hit[y0:y1, x0:x1], hit_id[y0:y1, x0:x1]
        closer = t < sub_t
        sub_t[closer] = t[closer]
        sub_id[closer] = i
    t_hit, hit_id = t_hit.ravel(), hit_id.ravel()
    if scene.wall is not None:
        n = unit(scene.wall.normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (n @ scene.wall.point_mm) / (rays @ n)
        closer = (t > 0) & (t < t_hit)
        t_hit[closer] = t[closer]
        hit_id[closer] = len(scene.beams)

    board_id = len(scene.beams) + 1
    if scene.board is not None:
        b = scene.board
        n = b.R[:, 2]
        w, h = b.target().size_mm()
        with np.errstate(divide="ignore", invalid="ignore"):  # rays along the board: no hit
            t = (n @ b.t) / (rays @ n)
            xy = _on_board(b, rays)  # every ray's, not a masked copy's first
            inside = ((t > 0) & (t < t_hit) & (xy[:, 0] > -b.margin_mm) & (xy[:, 0] < w + b.margin_mm)
                      & (xy[:, 1] > -b.margin_mm) & (xy[:, 1] < h + b.margin_mm))
        sel = np.nonzero(inside)[0]
        t_hit[sel] = t[sel]
        hit_id[sel] = board_id

    radiance = np.zeros(len(rays), dtype=np.float64)
    idx = np.nonzero(hit_id >= 0)[0]
    p = rays[idx] * t_hit[idx, None]
    normals = np.empty_like(p)
    albedo = np.empty(len(idx))
    specular = np.zeros(len(idx))
    shininess = np.ones(len(idx))
    ids = hit_id[idx]
    for i, beam in enumerate(scene.beams):
        m = ids == i
        if not m.any():
            continue
        normals[m] = _beam_normals(beam, p[m])
        albedo[m] = surface_albedo(beam, p[m])
        if beam.surface is not None and beam.surface.specular > 0:
            specular[m], shininess[m] = beam.surface.specular, beam.surface.shininess
    if scene.wall is not None:
        m = ids == len(scene.beams)
        normals[m] = unit(scene.wall.normal)
        albedo[m] = scene.wall.albedo
    if scene.board is not None:
        b = scene.board
        m = ids == board_id
        normals[m] = b.R[:, 2] * np.sign(-(p[m] @ b.R[:, 2]))[:, None]  # the side the camera sees
        albedo[m] = b.white - (b.white - b.black) * _board_darkness(b, grid, idx[m] + r0 * grid.shape[1], texture)
    view = -unit_rows(rays[idx])
    facing = np.clip(np.einsum("ij,ij->i", normals, view), 0, 1)
    radiance[idx] = scene.ambient * albedo * (0.5 + 0.5 * facing)
    shiny = specular > 0

    def glint(to_light: np.ndarray, sel: np.ndarray) -> np.ndarray:
        """Blinn-Phong specular term of the points ``sel`` (a mask of the hit points) lit
        from the unit directions ``to_light``."""
        half = unit_rows(to_light + view[sel])
        cos_h = np.clip(np.einsum("ij,ij->i", normals[sel], half), 0, 1)
        return specular[sel] * cos_h ** shininess[sel]

    for lamp in scene.lamps:
        to_lamp = unit_rows(lamp.position_mm - p)
        cos_in = np.clip(np.einsum("ij,ij->i", normals, to_lamp), 0, 1)
        radiance[idx] += lamp.power * albedo * cos_in
        if shiny.any():
            radiance[idx[shiny]] += lamp.power * glint(to_lamp[shiny], shiny) * (cos_in[shiny] > 0)

    for proj in scene.projectors:
        if lit is not None and proj.name not in lit:
            continue
        n = unit(proj.normal)
        delta = p @ n - n @ proj.position_mm
        reach = proj.thickness_mm / 2 + 12 * proj.edge_mm
        m = np.abs(delta) < reach
        if not m.any():
            continue
        pm, nm = p[m], normals[m]
        profile = 1 / (1 + np.exp((np.abs(delta[m]) - proj.thickness_mm / 2) / proj.edge_mm))
        to_proj = proj.position_mm - pm
        cos_in = np.clip(np.einsum("ij,ij->i", nm, unit_rows(to_proj)), 0, 1)
        start = pm + 1e-4 * nm
        seg = proj.position_mm - start
        for beam in scene.beams:
            blocked = np.isfinite(hit_beam(beam, start, seg, np.ones(len(seg))))
            cos_in[blocked] = 0
        radiance[idx[m]] += proj.power * albedo[m] * profile * cos_in
        sm = shiny[m]
        if sm.any():
            sel = np.zeros(len(idx), bool)
            sel[np.nonzero(m)[0][sm]] = True
            radiance[idx[sel]] += proj.power * profile[sm] * glint(unit_rows(to_proj[sm]), sel) * (cos_in[sm] > 0)

    return radiance


def unit_rows(v: np.ndarray) -> np.ndarray:
    """Each row of ``v`` (N, 3) scaled to unit length."""
    return v / np.sqrt(np.einsum("ij,ij->i", v, v))[:, None]  # no (N, 3) temporary of squares


def render(scene: Scene, rng: np.random.Generator, lit: frozenset[str] | None = None) -> np.ndarray:
    """Render and expose one frame; ``lit`` as in ``render_radiance`` (empty: a dark frame)."""
    return store(expose(render_radiance(scene, lit), scene.sensor, rng), scene.sensor)
