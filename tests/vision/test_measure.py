"""Rendered scenes measured end to end; truth comes from the scene, never from the pipeline."""

import math
from dataclasses import replace

import numpy as np
import pytest

from vision.geometry import angle_between_deg, distance_to_line, line_plane_intersection, silhouette_distance_px
from vision.centring import FOLLOW_CLEAR_PX
from vision.measure import ACCURACY_DEG, GIVE_RADIUS, Pipeline
from vision.render import render
from vision.rigs import misaligned_beam, thesis_angles_deg


def _errors(measurement, beams):
    out = {}
    for truth in beams:
        got = measurement.beam(truth.label)
        assert got.found, got.reason
        out[truth.label] = (angle_between_deg(truth.direction, got.direction),
                            distance_to_line(got.axis_points_mm, truth.centre_mm, truth.direction).max())
    return out


def test_station_frame_with_wall(station, station_frame):
    image, beams = station_frame
    m = Pipeline(station.calibration).measure(image)
    for label, (angle, dist) in _errors(m, beams).items():
        assert angle < 0.08, label
        assert dist < 0.4, label
    fixed = Pipeline(station.calibration, radius_mm=25.0).measure(image)
    for label, (angle, dist) in _errors(fixed, beams).items():
        assert dist < 0.2, label
    for beam in m.beams:
        assert len(beam.axis_points_mm) == 2
        assert beam.radius_mm == pytest.approx(25.0, abs=0.5)
        assert 0 < beam.direction_sigma_deg < 0.1 and 0 < beam.position_sigma_mm < 0.5
        assert all(part.stripe.traced for part in beam.stripes)


def test_a_walls_stripes_are_set_aside_untraced(station, station_frame):
    image, _ = station_frame
    m = Pipeline(station.calibration).measure(image)
    aside = [s for s in m.stripes if not s.traced]
    assert len(aside) >= 4  # the four light planes reach the wall beside the beams
    # Every point of a set-aside line, cast onto the wall, lies in some projector's slab.
    wall, cam = station.wall, station.calibration.camera
    for stripe in aside:
        rays = np.hstack([cam.undistort(stripe.centre_px), np.ones((len(stripe.centre_px), 1))])
        on_wall = rays * ((wall.normal @ wall.point_mm) / (rays @ wall.normal))[:, None]
        gap_mm = np.min([np.abs(on_wall @ p.normal - p.offset_mm) for p in station.calibration.planes], axis=0)
        assert np.all(gap_mm < 3.0), gap_mm.max()


def test_thesis_frame_both_methods(thesis, thesis_frame):
    image, beams = thesis_frame
    truth_angles = thesis_angles_deg(beams[0].direction)
    fit = Pipeline(thesis.calibration, radius_mm=thesis.beam_radius_mm).measure(image).beam("L")
    assert np.abs(np.subtract(thesis_angles_deg(fit.direction), truth_angles)).max() < 0.1
    # With the radius free, 320x240 frames leave the axis too uncertain to act on: right
    # if found, else the radius is asked for.
    free = Pipeline(thesis.calibration).measure(image).beam("L")
    assert free.found or GIVE_RADIUS in free.reason, free.reason
    if free.found:
        assert np.abs(np.subtract(thesis_angles_deg(free.direction), truth_angles)).max() < 0.1
    corners = Pipeline(thesis.calibration, method="corners").measure(image).beam("L")
    assert corners.found and corners.method == "corners"
    # The 1988 method's points lie on the lit surface, about a radius in front of the axis.
    d = distance_to_line(corners.axis_points_mm, beams[0].centre_mm, beams[0].direction)
    assert np.all((d > 10) & (d < 30))
    assert np.abs(np.subtract(thesis_angles_deg(corners.direction), truth_angles)).max() < 3.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_large_tilts_and_shifts_are_assigned(station, seed):
    """Beams tilted up to 20 deg and shifted up to 30 mm, wall behind: every stripe on its plane."""
    rng = np.random.default_rng(seed)
    beams = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=20, max_shift_mm=30) for lab in ("L", "K"))
    image = render(station.scene(beams, wall=True), rng)
    m = Pipeline(station.calibration, radius_mm=25.0).measure(image)
    for label, (angle, dist) in _errors(m, beams).items():
        assert angle < 0.15 and dist < 0.5, (label, angle, dist)


def test_missing_stripe_is_reported_not_guessed(station):
    rng = np.random.default_rng(5)
    beams = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=5, max_shift_mm=15) for lab in ("L", "K"))
    lit = frozenset({"L1", "L2", "K1"})
    image = render(station.scene(beams, wall=True), rng, lit=lit)
    m = Pipeline(station.calibration).measure(image)
    assert m.beam("L").found
    k = m.beam("K")
    assert not k.found and "K2" in k.reason


@pytest.mark.parametrize("tube_mm", [15.0, 24.0])
def test_with_the_radius_given_it_decides_between_two_tubes_only_where_one_alone_has_it(station, tube_mm):
    """A tube parallel to beam L beside it across both of its planes, 15 mm in radius (within
    the factor of two a candidate stripe's circle may be of the given 25 mm, so both sets of
    stripes are candidates): with the radius given, L is found, right, and its note names
    the 15 mm cylinder set aside. A tube of 24 mm (within the 10 % a beam's circles may be of
    it) is as much the beam: refused as ambiguous, both named."""
    import re

    from vision.geometry import unit

    rng = np.random.default_rng(21)
    beams = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=3, max_shift_mm=10) for lab in ("L", "K"))
    L = next(b for b in beams if b.label == "L")
    side = unit(np.cross(L.direction, unit(L.centre_mm)))
    side *= 1 if side[1] > 0 else -1  # below it in the image, away from K
    tube = replace(L, label="tube", radius_mm=tube_mm, centre_mm=L.centre_mm + side * (L.radius_mm + tube_mm + 30.0),
                   length_mm=L.length_mm * 1.3, albedo=0.7)
    m = Pipeline(station.calibration, radius_mm=25.0).measure(render(station.scene(beams + (tube,)), rng))
    got = m.beam("L")
    if tube_mm < 25.0 * 0.9:
        assert got.found, got.reason
        angle = angle_between_deg(L.direction, got.direction)
        dist = distance_to_line(got.axis_points_mm, L.centre_mm, L.direction).max()
        assert angle < ACCURACY_DEG and dist < 0.5, (angle, dist)
        said = re.search(r"not of the given radius: radius ([0-9.]+) mm", got.note or "")
        assert said and abs(float(said[1]) - tube_mm) < 3.0, got.note
    else:
        assert not got.found and got.reason.startswith("ambiguous: 2 cylinders"), got.reason


@pytest.mark.parametrize("seed", [21, 22])
def test_a_second_tube_across_a_beams_planes_is_an_ambiguity_not_a_choice(station, seed):
    """A thinner tube parallel to beam L, beside it and crossing both of its light planes:
    both are cylinders the stripes fit. Radius free, L is refused, the reason naming both
    and what would decide; radius given, the tube does not fit it and L is found, right;
    the station's beam region decides too."""
    import re
    from dataclasses import replace

    from vision.geometry import unit
    from vision.render import Beam

    rng = np.random.default_rng(seed)
    beams = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=3, max_shift_mm=10) for lab in ("L", "K"))
    L = next(b for b in beams if b.label == "L")
    side = unit(np.cross(L.direction, unit(L.centre_mm)))  # beside it as the camera sees it
    side *= 1 if side[1] > 0 else -1  # below it in the image, away from K
    tube = replace(L, label="tube", radius_mm=10.0, centre_mm=L.centre_mm + side * (L.radius_mm + 10.0 + 35.0),
                   length_mm=L.length_mm * 1.3, albedo=0.7)
    image = render(station.scene(beams + (tube,)), rng)
    free = Pipeline(station.calibration).measure(image)
    why = free.beam("L").reason or ""
    assert not free.beam("L").found and why.startswith("ambiguous: 2 cylinders"), why
    radii = sorted(float(r) for r in re.findall(r"radius ([0-9.]+) mm at", why))
    assert abs(radii[0] - 10.0) < 3.0 and abs(radii[1] - 25.0) < 5.0, why
    assert "give the beams' radius" in why
    given = Pipeline(station.calibration, radius_mm=25.0).measure(image)
    for label, (angle, dist) in _errors(given, beams).items():
        assert angle < 0.1 and dist < 0.5, (label, angle, dist)
    assert free.beam("K").found, free.beam("K").reason
    assert "narrow the station's beam region" in why
    # The station's beam region decides, radius free: a box round the beams' middles that
    # leaves the tube's out. L is found, right, and says what was set aside; a box that
    # leaves L out refuses it, naming the cylinders outside.
    middles = np.array([b.centre_mm for b in beams])
    lo, hi = middles.min(axis=0) - 30.0, middles.max(axis=0) + 30.0
    assert not ((lo <= tube.centre_mm) & (tube.centre_mm <= hi)).all()
    boxed = Pipeline(station.calibration, region_mm=(lo, hi)).measure(image)
    for label, (angle, dist) in _errors(boxed, beams).items():
        assert angle < 0.1 and dist < 0.5, (label, angle, dist)
    note = boxed.beam("L").note or ""
    assert note.startswith("cylinders outside the station's beam region set aside: radius"), note
    assert abs(float(re.search(r"radius ([0-9.]+) mm", note).group(1)) - 10.0) < 3.0, note
    assert boxed.beam("L").to_json()["note"] == note and boxed.beam("K").note is None
    far = np.array([L.centre_mm[0] + 2 * L.length_mm, -1e3, 1.0])
    elsewhere = Pipeline(station.calibration, region_mm=(far, far + 1.0)).measure(image).beam("L")
    assert not elsewhere.found and "in the station's beam region (outside it: radius" in elsewhere.reason


def test_strong_ambient_with_dark_frame(station):
    rng = np.random.default_rng(6)
    beams = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=5, max_shift_mm=15) for lab in ("L", "K"))
    scene = station.scene(beams, ambient=0.6)
    image, dark = render(scene, rng), render(scene, rng, lit=frozenset())
    m = Pipeline(station.calibration, radius_mm=25.0).measure(image, dark)
    for label, (angle, dist) in _errors(m, beams).items():
        assert angle < 0.08 and dist < 0.2, label


def test_a_dark_frame_shows_the_albedo_under_a_textured_stripe(station):
    """Textured beams (30 % albedo noise, 2 mm grain) in strong room light with a dark frame:
    the stripe's light is scaled by the albedo under it, which the dark frame shows; divided
    by it, every beam is measured within the issue's targets (0.1 deg, 0.5 mm). On the same
    scene with plain beams the dark frame is not read as a fine texture."""
    from dataclasses import replace

    from vision.render import Surface
    from vision.stripes import centring_signal

    rng = np.random.default_rng(12)
    plain = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=5, max_shift_mm=15) for lab in ("L", "K"))
    for texture in (0.0, 0.3):
        beams = tuple(replace(b, surface=Surface(texture=texture, texture_mm=2.0, seed=40 + i))
                      for i, b in enumerate(plain))
        scene = station.scene(beams, ambient=0.3)
        image, dark = render(scene, rng), render(scene, rng, lit=frozenset())
        m = Pipeline(station.calibration, radius_mm=25.0).measure(image, dark)
        smooth_px = 0.25 * Pipeline(station.calibration).stripe_params.max_width_px
        textured = [centring_signal(image, dark, s.bbox, smooth_px)[1].textured
                    for b in m.beams for s in (p.stripe for p in b.stripes)]
        assert all(t == (texture > 0) for t in textured), texture
        for label, (angle, dist) in _errors(m, beams).items():
            assert angle < 0.1 and dist < 0.5, (texture, label, angle, dist)


@pytest.mark.slow  # twelve renders
def test_a_slow_texture_under_a_stripe_is_divided_out_too(station):
    """Textured beams in room light with a dark frame, the texture's grain 6 mm: coarser
    than the fine test of ``centring_signal`` sees, and the kind that moves a stripe most
    (its slope is common to long stretches). The room's light along each stripe varies as
    its peaks do, so the stripe is divided by it: over six poses every beam's fit is within
    the issue's accuracy (0.1 deg, 0.5 mm) and four of its sigmas, and all but one at most
    are found (a beam at the found gate's limit is refused as too uncertain). (Read from the
    room's light but not divided, one was 0.126 deg off at 5.2 sigmas.)"""
    from vision.render import Surface

    refused = 0
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        beams = tuple(replace(misaligned_beam(station, lab, rng, max_tilt_deg=5, max_shift_mm=15),
                              surface=Surface(texture=0.3, texture_mm=6.0, seed=40 + 7 * seed + i))
                      for i, lab in enumerate(("L", "K")))
        scene = station.scene(beams, ambient=0.3)
        image, dark = render(scene, rng), render(scene, rng, lit=frozenset())
        m = Pipeline(station.calibration, radius_mm=25.0).measure(image, dark)
        for truth in beams:
            got = m.beam(truth.label)
            assert got.found or got.reason.startswith("too uncertain"), (seed, truth.label, got.reason)
            refused += not got.found
            fit = got.fit
            angle = angle_between_deg(truth.direction, fit.direction)
            ends = [line_plane_intersection(fit.point_mm, fit.direction, p.normal, p.offset_mm)
                    for p in station.calibration.planes_of(truth.label)]
            dist = float(distance_to_line(np.array(ends), truth.centre_mm, truth.direction).max())
            assert angle < 0.1 and dist < 0.5, (seed, truth.label, angle, dist)
            assert angle <= 4 * fit.direction_sigma_deg and dist <= 4 * fit.sigma_at_mm(np.array(ends)).max(), (
                seed, truth.label)
    assert refused <= 1


def test_no_beams_in_view(station):
    rng = np.random.default_rng(8)
    image = render(station.scene((), wall=True), rng)
    m = Pipeline(station.calibration).measure(image)
    assert [c.found for c in m.beams] == [False, False]
    assert all("not found" in c.reason for c in m.beams)


def test_a_beam_with_three_light_planes_and_any_label(station):
    """Labels are free and a beam may have more than two planes: one axis point per plane."""
    import dataclasses

    from vision.render import Projector

    x_axis = np.array([1.0, 0.0, 0.0])
    projectors = tuple(Projector(name, np.array([x, -330.0, 100.0]), x_axis, thickness_mm=2.5, edge_mm=0.5)
                       for name, x in (("A", -320.0), ("B", -230.0), ("C", -150.0)))
    rig = dataclasses.replace(station, projectors=projectors, labels=("left beam",) * 3,
                              nominal={"left beam": station.nominal["L"]})
    rng = np.random.default_rng(17)
    beam = misaligned_beam(rig, "left beam", rng, max_tilt_deg=5, max_shift_mm=15)
    m = Pipeline(rig.calibration, radius_mm=25.0).measure(render(rig.scene((beam,)), rng))
    got = m.beam("left beam")
    assert got.found, got.reason
    assert len(got.axis_points_mm) == 3
    assert np.allclose([p[0] for p in got.axis_points_mm], [-320, -230, -150], atol=1e-6)  # on the planes
    assert angle_between_deg(got.direction, beam.direction) < 0.05
    assert distance_to_line(got.axis_points_mm, beam.centre_mm, beam.direction).max() < 0.1


def _stripe_on(axis_point, direction, radius_mm, plane, *, facing=True, n=60):
    """Points where ``plane`` cuts the cylinder (axis through ``axis_point`` along
    ``direction``), on the half facing the camera at the origin (or the far half)."""
    from vision.geometry import line_plane_intersection, perpendicular_basis

    d = np.asarray(direction, float) / np.linalg.norm(direction)
    centre = line_plane_intersection(np.asarray(axis_point, float), d, plane.normal, plane.offset_mm)
    e1, e2 = perpendicular_basis(d)
    view = -centre - (-centre @ d) * d  # across the axis, towards the camera
    phi0 = math.atan2(view @ e2, view @ e1) + (0.0 if facing else math.pi)
    phi = phi0 + np.linspace(-1.0, 1.0, n)  # 115 deg of arc about the view
    ring = np.outer(np.cos(phi), e1) + np.outer(np.sin(phi), e2)
    # Each generator point carried along the axis onto the plane.
    p = centre + radius_mm * ring
    t = (plane.offset_mm - p @ plane.normal) / (d @ plane.normal)
    return p + np.outer(t, d)


def _judge(planes, axis_point, direction, radius_fit, stripes, radius_given):
    from vision.axis import CylinderFit
    from vision.measure import plausibility
    from vision.results import PlaneStripe

    fit = CylinderFit(np.asarray(axis_point, float), np.asarray(direction, float) / np.linalg.norm(direction),
                      radius_fit, 0.01, 0.01, 0.01, np.zeros(1))
    parts = [PlaneStripe(plane, None, pts, np.zeros((len(pts), 2)), None, None) for plane, pts in zip(planes, stripes)]
    return plausibility(fit, parts, radius_given, max_tilt_deg=45.0, radius_tolerance=0.1)


@pytest.mark.parametrize("radius_given", [25.0, None])
def test_plausibility_rejects_a_good_fit_to_the_wrong_stripes(station, radius_given):
    planes = station.calibration.planes_of("L")
    centre, nominal = station.nominal["L"]
    n = planes[0].normal
    # A real beam tilted 20 deg from its planes' normal: accepted.
    tilted = np.cos(np.radians(20)) * nominal + np.sin(np.radians(20)) * np.cross(nominal, [0, 0, 1.0]) / \
        np.linalg.norm(np.cross(nominal, [0, 0, 1.0]))
    assert abs(np.degrees(np.arccos(abs(tilted @ n))) - 20) < 5
    ok = [_stripe_on(centre, tilted, 25.0, p) for p in planes]
    assert _judge(planes, centre, tilted, 25.0, ok, radius_given) is None
    # A cylinder along the camera's depth through the same stripes' region: 80 deg off.
    depth = np.cross(n, np.cross([0, 0, 1.0], n))
    depth = 0.17 * n + depth / np.linalg.norm(depth)
    why = _judge(planes, centre, depth, 25.0, [_stripe_on(centre, depth, 25.0, p) for p in planes], radius_given)
    assert why is not None and why.startswith("implausible direction") and "at most 45" in why
    # One stripe on a 10 mm tube behind the beam.
    thin = [_stripe_on(centre, nominal, 25.0, planes[0]), _stripe_on(centre, nominal, 10.0, planes[1])]
    why = _judge(planes, centre, nominal, 25.0 if radius_given else 17.5, thin, radius_given)
    assert why is not None and why.startswith("implausible radius") and planes[1].name in why
    # Stripes on the far side of the beam (what the camera cannot see).
    far = [_stripe_on(centre, nominal, 25.0, p, facing=False) for p in planes]
    why = _judge(planes, centre, nominal, 25.0, far, radius_given)
    assert why is not None and why.startswith("implausible side")


def test_a_red_laser_on_a_colour_camera_is_measured_on_its_channel(station, station_frame, write_png):
    # A colour frame: the stripes (and the scene) in red only; green and blue a bright,
    # uneven room light that the grey conversion would mix into the stripes.
    from vision.images import ImageError, load_image

    image, beams = station_frame
    rng = np.random.default_rng(4)
    room = np.clip(150 + 40 * np.sin(np.arange(image.shape[1]) / 37.0)[None, :] +
                   rng.normal(0, 8, image.shape), 0, 255).astype(np.uint8)
    bgr = np.dstack([room, room, image])
    path = write_png("colour.png", bgr)
    red = load_image(path, channel="red")
    assert np.array_equal(red, image)  # the stripe's channel, untouched
    m = Pipeline(station.calibration, radius_mm=25.0).measure(red)
    for label, (angle, dist) in _errors(m, beams).items():
        assert angle < 0.08 and dist < 0.2, (label, angle, dist)  # as the grey station frame above
    grey = write_png("grey.png", image)
    with pytest.raises(ImageError, match="needs a colour image"):
        load_image(grey, channel="red")
    with pytest.raises(ImageError, match="channel: expected one of"):
        load_image(path, channel="violet")


def test_a_refusal_names_only_the_remedies_the_frame_did_not_have():
    from vision.measure import DARK_FRAME, other_objects, surface_remedies

    radius = "give the beams' radius"
    for given in (True, False):
        for dark in (True, False):
            said = surface_remedies(radius_given=given, dark_given=dark)
            assert "clean the beam" in said and (DARK_FRAME in said) == (not dark) and (radius in said) == (not given)
        assert (radius in other_objects(given)) == (not given)


def _followed_points(part, detected) -> int:
    """How many of a fitted stripe's points lie past the detection it grew from (0 when it
    is the detection itself)."""
    grown = part.stripe.centre_px
    for raw in detected:
        n = len(raw.centre_px)
        for k in range(len(grown) - n + 1):
            if np.array_equal(grown[k:k + n], raw.centre_px):
                return len(grown) - n
    raise AssertionError("a fitted stripe that no detection is part of")


def _off_curve_px(part, truth, camera) -> np.ndarray:
    """Each fitted centre's distance from the true stripe along the generator, px: its
    triangulated point's radial distance from the true surface, over how far a pixel's
    shift there moves it (the true beam's geometry alone)."""
    d = truth.direction / np.linalg.norm(truth.direction)

    def off_axis(p):
        q = p - truth.centre_mm
        return np.linalg.norm(q - np.outer(q @ d, d), axis=1)

    uv = part.centre_px
    pts = part.plane.triangulate(camera.undistort(uv))
    gen = camera.project(pts + d) - uv
    gen /= np.linalg.norm(gen, axis=1, keepdims=True)
    moved = part.plane.triangulate(camera.undistort(uv + 0.5 * gen))
    return (off_axis(pts) - truth.radius_mm) / ((off_axis(moved) - off_axis(pts)) / 0.5)


def test_faint_stripes_are_followed_toward_the_silhouette_and_stay_on_the_beam(station):
    """Stripes some 20 grey levels over a bright room (the stress set's faintest measurable)
    leave a fit too uncertain; followed along the fitted cylinder, they reach toward the
    silhouette, every centre stays on the true stripe and what is found is right."""
    pipeline = Pipeline(station.calibration, radius_mm=station.beam_radius_mm)
    cam = station.calibration.camera
    followed = 0
    for seed in (4, 9, 16):
        rng = np.random.default_rng(seed)
        beams = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=5, max_shift_mm=15) for lab in ("L", "K"))
        scene = station.scene(beams, ambient=0.8)
        scene = replace(scene, projectors=tuple(replace(p, power=20 / 255 / (0.8 * 0.7)) for p in scene.projectors))
        m = pipeline.measure(render(scene, rng))
        for truth in beams:
            got = m.beam(truth.label)
            for part in got.stripes:
                followed += _followed_points(part, m.stripes)
                # At this light a centre's noise is up to half a pixel at a stripe's faint end
                # (its information bound there); a point followed off the beam would be off by
                # many pixels.
                assert np.abs(_off_curve_px(part, truth, cam)).max() < 2.0, (seed, truth.label, part.plane.name)
                assert silhouette_distance_px(cam, truth.centre_mm, truth.direction, truth.radius_mm,
                                              part.centre_px).min() > FOLLOW_CLEAR_PX - 0.5
            if got.found:
                angle = angle_between_deg(truth.direction, got.direction)
                assert angle < ACCURACY_DEG and angle < 4 * got.direction_sigma_deg, (seed, truth.label, angle)
    assert followed >= 24  # two points a stripe on average, twelve stripes


def test_stripes_of_a_certain_fit_are_not_followed(station, station_frame):
    image, _ = station_frame
    m = Pipeline(station.calibration, radius_mm=station.beam_radius_mm).measure(image)
    assert all(b.found for b in m.beams)
    assert all(_followed_points(part, m.stripes) == 0 for b in m.beams for part in b.stripes)


def test_a_shiny_beams_glint_is_left_out_and_what_is_found_is_right(station):
    """A shiny beam mirrors the projector into the camera: a stretch of its stripe several
    times brighter than the rest, whose centres the lobe moves together (the texture bound
    took it for texture and refused these beams as too uncertain). Its lobe is left out:
    each beam is found, within the accuracy and its own 4 sigma, and a stripe that glints
    keeps none of its points where its light is more than twice the rest's."""
    from vision.bias import GLINT_RATIO, above_trend
    from vision.render import Lamp, Surface

    pipeline = Pipeline(station.calibration, radius_mm=station.beam_radius_mm)
    glinting = 0
    for seed in (3, 8, 13):
        rng = np.random.default_rng(seed)
        beams = tuple(replace(misaligned_beam(station, lab, rng, max_tilt_deg=5, max_shift_mm=15), albedo=0.4,
                              surface=Surface(seed=seed + k, specular=4.0, shininess=100.0))
                      for k, lab in enumerate(("L", "K")))
        scene = replace(station.scene(beams), lamps=(Lamp(np.array([200.0, -600.0, 100.0]), power=0.2),))
        m = pipeline.measure(render(scene, rng))
        for truth in beams:
            got = m.beam(truth.label)
            assert got.found, (seed, truth.label, got.reason)
            angle = angle_between_deg(truth.direction, got.direction)
            assert angle < ACCURACY_DEG and angle < 4 * got.direction_sigma_deg, (seed, truth.label, angle)
            for part in got.stripes:
                stripe = part.stripe  # as detected (and followed), before it was centred
                bright = above_trend(stripe.centre_px, stripe.peak) > math.log(GLINT_RATIO)
                if bright.any():
                    glinting += 1
                    kept_to_lobe = np.linalg.norm(part.centre_px[:, None] - stripe.centre_px[bright][None], axis=2)
                    assert kept_to_lobe.min() > 1.0, (seed, truth.label, part.plane.name)
    assert glinting >= 3


def test_blurs_shifts_are_undone_where_the_light_sheet_was_measured(station, monkeypatch):
    """Defocus (a point-spread function of 3 px) moves a curved stripe's centres toward its
    centre of curvature and, where its light fades toward the limbs, along the generator, all
    to one side (``vision.bias.blur_curve_px``, ``blur_slope_px``). With the light sheet's
    thickness from calibration both are foreseen and undone, and at most ``BLUR_LEFT`` of
    them is left: on noise-free renders of four poses, the radius free, the direction's RMS
    error and the radius' are at most that share of what they are with the shifts left in."""
    import vision.centring
    from vision.bias import BLUR_LEFT
    from vision.render import render_radiance
    from vision.sensor import Optics, expose, store

    assert all(p.sheet_mm is not None for p in station.calibration.planes)
    scenes = []
    for seed in (2, 3, 4, 5):
        rng = np.random.default_rng(seed)
        beams = tuple(misaligned_beam(station, lab, rng, max_tilt_deg=5, max_shift_mm=15) for lab in ("L", "K"))
        scene = replace(station.scene(beams), optics=Optics(blur_px=3.0))
        scenes.append((store(expose(render_radiance(scene), scene.sensor, rng, np.float32(0)), scene.sensor), beams))

    def errors():
        pipeline = Pipeline(station.calibration)
        out = []
        for image, beams in scenes:
            m = pipeline.measure(image)
            for truth in beams:
                fit = m.beam(truth.label).fit
                out.append((angle_between_deg(truth.direction, fit.direction), fit.radius_mm - truth.radius_mm))
        return np.sqrt(np.mean(np.square(out), axis=0))

    undone = errors()
    for name in ("blur_curve_px", "blur_slope_px"):
        monkeypatch.setattr(vision.centring, name, lambda c, *args: np.zeros(len(c)))
    left_in = errors()
    assert (undone <= BLUR_LEFT * left_in).all(), (undone, left_in)


def test_a_stripes_mean_skew_is_bounded_by_what_its_noise_does_not_explain():
    """Each profile's skew is noisy on a faint stripe; the stripe's whole shift is bounded by
    their mean less what their scatter alone would put there. Skews of pure noise (60 a
    stripe, sd 0.2 px) leave a bound whose mean square is at most 0.6 of the plain mean's
    (the floor at zero keeps 0.48 of it: E[(X - 1)+] of a chi-square of one degree, and the
    scatter of 400 draws); a real 0.1 px common skew under the same noise is kept, its
    median within 0.08-0.12 px."""
    from vision.centring import _mean_beyond_noise

    rng = np.random.default_rng(4)
    noise = 0.2 * rng.standard_normal((400, 60))
    plain = np.mean(noise.mean(axis=1) ** 2)
    beyond = np.mean([_mean_beyond_noise(v) ** 2 for v in noise])
    assert beyond <= 0.6 * plain, (beyond, plain)
    real = np.median([_mean_beyond_noise(0.1 + v) for v in noise])
    assert 0.08 <= real <= 0.12, real


def test_points_on_what_a_stripe_runs_on_to_are_left_out(station, station_frame, monkeypatch):
    """A stripe that runs on to a bracket in line with it in the image carries on its end
    points far off the beam (3-6 mm on the stress bench's brackets). The robust fit nearly
    ignores them, but they took the covariance ten times past the clean one's; eight such
    points, 4 mm off, on the end of one stripe: the beam is measured as without them (its
    direction within 0.005 deg of it, its sigma within 10 %)."""
    import vision.measure

    image, beams = station_frame
    pipe = Pipeline(station.calibration, radius_mm=25.0)
    clean = pipe.measure(image).beam("L")
    recentre = vision.measure.recentre

    def running_on(parts, *args, **kwargs):
        out = recentre(parts, *args, **kwargs)
        first = out[0]
        d = clean.direction
        radial = first.points_mm[-1] - clean.axis_points_mm[0]
        radial -= (radial @ d) * d
        radial /= np.linalg.norm(radial)
        step = first.points_mm[-1] - first.points_mm[-2]
        more = first.points_mm[-1] + np.outer(np.arange(1, 9), step) + 4.0 * radial
        px = first.centre_px[-1] + np.outer(np.arange(1, 9), first.centre_px[-1] - first.centre_px[-2])
        extra = replace(first, points_mm=np.vstack([first.points_mm, more]), centre_px=np.vstack([first.centre_px, px]),
                        weights=np.concatenate([first.weights, np.repeat(first.weights[-1:], 8)]),
                        blur_mm=None if first.blur_mm is None else np.hstack([first.blur_mm,
                                                                              np.zeros((len(first.blur_mm), 8))]),
                        skew_mm=np.concatenate([first.skew_mm, np.repeat(first.skew_mm[-1:], 8)]))
        return [extra, *out[1:]]

    monkeypatch.setattr(vision.measure, "recentre", running_on)
    got = pipe.measure(image).beam("L")
    assert got.found, got.reason
    assert angle_between_deg(got.direction, clean.direction) < 0.005
    assert got.direction_sigma_deg == pytest.approx(clean.direction_sigma_deg, rel=0.1)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_thinner_tube_that_hides_a_beams_stripes_is_not_taken_for_the_beam(station, seed):
    """The stress bench's seed 4 frame: a tube 13.7 mm in radius, 40 mm clear of beam K and
    in front of it, across both of its planes, hides most of the beam's own stripes. With
    the radius free the tube's stripes fit a cylinder and were reported as K, 86 mm off (every
    one of 10 noise draws). What is left of the beam's stripe on one plane is a circle 1.1-2
    times that radius, beside it: K is refused as ambiguous, naming both cylinders and the
    radius as what decides. With the radius given, no K is found off the beam."""
    import re

    from vision.render import Beam

    k_direction = np.array([0.9965911, 0.06532472, 0.05038712])
    beams = (Beam("L", np.array([-210.0, -12.305919, 523.767827]), np.array([0.99996985, 0.0064563, 0.0043139]),
                  25.0, 380.0),
             Beam("K", np.array([210.0, -6.280161, 534.515911]), k_direction, 25.0, 380.0))
    tube = Beam("tube", np.array([184.339095, -51.757563, 459.468587]), k_direction, 13.731284, 456.0, albedo=0.7)
    image = render(station.scene(beams + (tube,)), np.random.default_rng(seed))
    free = Pipeline(station.calibration).measure(image).beam("K")
    why = free.reason or ""
    assert not free.found and why.startswith("ambiguous: 2 cylinders"), (why, free.axis_points_mm)
    radii = sorted(float(r) for r in re.findall(r"radius ([0-9.]+) mm at", why))
    assert abs(radii[0] - 13.7) < 2.0 and abs(radii[1] - 25.0) < 5.0, why
    assert "give the beams' radius" in why
    given = Pipeline(station.calibration, radius_mm=25.0).measure(image).beam("K")
    if given.found:
        assert distance_to_line(given.axis_points_mm, beams[1].centre_mm, beams[1].direction).max() < 0.5
