import math

import cv2
import numpy as np
import pytest

from vision.stripes import centring_signal, detect_stripes


def _line_image(angle_deg, *, width_px=2.5, levels=256, noise=0.01, ambient=0.0, seed=0, shape=(240, 320)):
    """A straight stripe of Gaussian profile through the image centre; returns image, point, normal."""
    h, w = shape
    c = np.array([w / 2 + 0.37, h / 2 - 0.21])
    t = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    n = np.array([-t[1], t[0]])
    # Integrate each pixel over 4x4 sub-samples.
    off = (np.arange(4) + 0.5) / 4 - 0.5
    ys, xs = np.mgrid[0:h, 0:w]
    acc = np.zeros((h, w))
    for oy in off:
        for ox in off:
            d = (xs + ox - c[0]) * n[0] + (ys + oy - c[1]) * n[1]
            along = (xs + ox - c[0]) * t[0] + (ys + oy - c[1]) * t[1]
            acc += np.exp(-0.5 * (d / (width_px / 2.355)) ** 2) * (np.abs(along) < 80)
    img = 0.8 * acc / 16 + ambient * (0.5 + 0.5 * xs / w)
    img += noise * np.random.default_rng(seed).standard_normal(img.shape)
    q = np.clip(np.rint(img * (levels - 1)), 0, levels - 1) * (255 // (levels - 1))
    return q.astype(np.uint8), c, n


@pytest.mark.parametrize("angle", [0.0, 17.0, 45.0, 77.0, 90.0, 133.0])
def test_centre_line_any_orientation(angle):
    img, c, n = _line_image(angle)
    stripes = detect_stripes(img)
    assert len(stripes) == 1
    offsets = (stripes[0].centre_px - c) @ n
    assert abs(np.mean(offsets)) < 0.02
    assert np.sqrt(np.mean(offsets**2)) < 0.08
    assert len(stripes[0].centre_px) > 120


@pytest.mark.parametrize("angle", [8.0, 61.0])
def test_centre_line_with_16_grey_levels_and_ambient(angle):
    img, c, n = _line_image(angle, width_px=4.0, levels=16, noise=0.02, ambient=0.3)
    stripes = detect_stripes(img)
    assert len(stripes) == 1
    offsets = (stripes[0].centre_px - c) @ n
    assert abs(np.mean(offsets)) < 0.05


def test_dark_frame_removes_ambient_structure():
    img, c, n = _line_image(30.0, noise=0.0)
    clutter = np.zeros_like(img)
    clutter[20:60, 20:300:7] = 200  # bright bars that are there with projectors off too
    lit = np.maximum(img, clutter)
    assert len(detect_stripes(lit)) > 1
    stripes = detect_stripes(lit, clutter)
    assert len(stripes) == 1
    assert abs(np.mean((stripes[0].centre_px - c) @ n)) < 0.05


def test_empty_frame_has_no_stripes():
    rng = np.random.default_rng(1)
    img = np.clip(20 + 3 * rng.standard_normal((240, 320)), 0, 255).astype(np.uint8)
    assert detect_stripes(img) == []


def test_centring_signal_takes_off_ambient_light_but_not_the_dark_frames_noise():
    rng = np.random.default_rng(2)
    ys, xs = np.mgrid[0:200, 0:300]
    ambient = 60 + 0.2 * xs + 0.1 * ys  # smooth ambient light, the same in both frames
    lit = np.clip(np.rint(ambient + 40 + 4 * rng.standard_normal(xs.shape)), 0, 255).astype(np.uint8)
    dark = np.clip(np.rint(ambient + 4 * rng.standard_normal(xs.shape)), 0, 255).astype(np.uint8)
    box = (100, 50, 200, 150)
    roi, _ = centring_signal(lit, dark, box, 3.0)
    assert roi.shape == (100, 100) and roi.dtype == np.float32
    assert abs(float(roi.mean()) - 40) < 0.5  # the ambient light is gone
    # Its noise is the lit frame's (4 grey levels), not lit and dark together (5.7).
    assert 3.7 < float(roi.std()) < 4.4
    assert np.array_equal(centring_signal(lit, None, box, 3.0)[0], lit[50:150, 100:200].astype(np.float32))


def test_a_skewed_profile_is_measured_as_skewed():
    """The centroid against the middle of the half-peak crossings: zero on a symmetric
    stripe wherever it lies between pixels; with a shoulder on one side (a glint's or a
    neighbour's light under the stripe) what the continuous profile gives, to within the
    half-pixel sampling of an image's pixels."""
    from vision.profiles import centroid_along

    x = np.arange(40, dtype=np.float32)
    rows = []
    for c in (19.0, 19.3, 19.5):
        rows.append(100 * np.exp(-0.5 * ((x - c) / 1.5) ** 2))
    shoulder = 100 * np.exp(-0.5 * ((x - 19.0) / 1.5) ** 2) + 40 * np.exp(-0.5 * ((x - 21.5) / 1.0) ** 2)
    rows.append(shoulder)
    signal = np.repeat(np.array(rows, np.float32)[:, None, :], 3, axis=1).reshape(-1, 40)[1::3]
    pts = np.array([[19.0, k] for k in range(len(rows))], np.float32)
    skews = centroid_along(signal, pts, np.array([[1.0, 0.0]] * len(rows)), 8.0).skews_px
    assert np.abs(skews[:3]).max() < 0.02
    # Independently: the centroid (above a quarter of the peak) and the half-peak crossings
    # of the shoulder's profile, on a fine grid.
    fine = np.linspace(11, 27, 16001)
    prof = 100 * np.exp(-0.5 * ((fine - 19.0) / 1.5) ** 2) + 40 * np.exp(-0.5 * ((fine - 21.5) / 1.0) ** 2)
    w = np.clip(prof - 0.25 * prof.max(), 0, None)
    above = fine[prof > 0.5 * prof.max()]
    expected = (w * fine).sum() / w.sum() - 0.5 * (above[0] + above[-1])
    assert abs(expected) > 0.03 and 0.5 < skews[3] / expected < 1.5, (skews[3], expected)


def test_room_light_on_a_textured_surface_is_divided_out_of_the_centre():
    """Each profile is a stripe on a surface whose albedo slopes across it (texture), lit
    also by the room: the albedo scales both. The centroid moves by the slope times the
    profile's variance; divided by the albedo read at the ends, the true centre comes back.
    On a plain surface with noise only, nothing is divided (the same centres)."""
    from vision.profiles import centroid_along

    rng = np.random.default_rng(3)
    x = np.arange(40, dtype=np.float64)
    n, centre = 60, 19.25
    slopes = rng.uniform(-0.06, 0.06, n)  # albedo change per pixel (texture at a few mm)
    albedo = 1.0 + slopes[:, None] * (x - centre)
    rows = albedo * (60.0 + 120.0 * np.exp(-0.5 * ((x - centre) / 1.6) ** 2))
    signal = rows.astype(np.float32)
    pts = np.column_stack([np.full(n, 19.0), np.arange(n)]).astype(np.float32)
    dirs = np.array([[1.0, 0.0]] * n)
    plain, *_ = centroid_along(signal, pts, dirs, 8.0)
    divided, *_ = centroid_along(signal, pts, dirs, 8.0, albedo=True)
    assert np.abs(plain[:, 0] - centre).max() > 0.1  # the slope times the variance: up to 0.15 px
    assert np.abs(divided[:, 0] - centre).max() < 0.03
    flat = (60.0 + 120.0 * np.exp(-0.5 * ((x - centre) / 1.6) ** 2))[None] + rng.normal(0, 2.0, (n, 40))
    a, *_ = centroid_along(flat.astype(np.float32), pts, dirs, 8.0)
    b, *_ = centroid_along(flat.astype(np.float32), pts, dirs, 8.0, albedo=True)
    assert np.array_equal(a, b)


@pytest.mark.parametrize("corr_px", [4.0, 8.0, 16.0])
def test_a_textured_stripes_whole_shift_is_foreseen_from_its_peaks(corr_px):
    """Texture scales a stripe's light: its slope across each profile moves the centroid, and
    the part common to the whole stripe moves the axis unseen. Simulated profiles (a Gaussian
    stripe on an isotropic log-normal texture, 25 % at several grains, and sensor noise): the
    whole-stripe shift the peaks foretell (``vision.bias.texture_shift_px``) is within a factor of two of
    the centroids' real mean shift over 80 stripes (an estimate half the truth would turn the
    target's 4 sigma into 2), and a plain stripe's is a fraction of it."""
    from vision.bias import texture_shift_px

    rng = np.random.default_rng(int(corr_px))
    sigma_px, px_per_mm = 4.0, 4.0
    x = np.arange(64) - 32.0

    def one(amount):
        field = cv2.GaussianBlur(rng.standard_normal((384, 64)).astype(np.float32), (0, 0), corr_px)[32:-32]
        albedo = np.exp(amount * field / field.std())
        prof = albedo[::4] * np.exp(-0.5 * (x / sigma_px) ** 2) + 0.03 * rng.standard_normal((80, 64))
        w = np.clip(prof - 0.25 * prof.max(axis=1, keepdims=True), 0, None)
        shift = float(((w * x).sum(axis=1) / w.sum(axis=1)).mean())
        points_mm = np.column_stack([np.arange(80.0), np.zeros(80), np.zeros(80)])  # a profile each mm
        return shift, texture_shift_px(points_mm, prof.max(axis=1), np.full(80, 2.355 * sigma_px),
                                        np.full(80, px_per_mm))

    shifts, foreseen = np.array([one(0.25) for _ in range(80)]).T
    ratio = math.sqrt(np.mean(foreseen ** 2) / np.mean(shifts ** 2))
    assert 0.5 < ratio < 2.0, ratio
    plain = np.array([one(0.0)[1] for _ in range(20)])
    assert math.sqrt(np.mean(plain ** 2)) < 0.2 * math.sqrt(np.mean(foreseen ** 2))


def test_a_glint_is_not_taken_for_texture_where_the_room_light_shows_the_albedo():
    """A glint of the projector brightens a stretch of the stripe many times over, but it
    varies with the surface's normal only: along the stripe, not across it, so it moves no
    centroid. The peaks take it for texture; a dark frame in room light shows the albedo
    without it. Simulated as above (80 profiles, and a dark image of the same albedo at 40
    grey levels with noise): read from the room's light, ``texture_shift_px`` of a plain
    glinting stripe is no more than twice a plain stripe's from its peaks (the peaks give
    many times it), and on a textured stripe, with the glint or without, it foresees the
    real mean shift within a factor of two."""
    from vision.bias import texture_shift_px
    from vision.stripes import room_light_along

    rng = np.random.default_rng(7)
    sigma_px, px_per_mm = 4.0, 4.0
    x = np.arange(64) - 32.0
    glint = 1 + 6 * np.exp(-0.5 * ((np.arange(80) - 40) / 6.0) ** 2)  # along the stripe only
    points_mm = np.column_stack([np.arange(80.0), np.zeros(80), np.zeros(80)])  # a profile each mm
    centres_px = np.column_stack([np.full(80, 32.0), 4.0 * np.arange(80)])  # in the dark image

    def one(amount, shine):
        field = cv2.GaussianBlur(rng.standard_normal((384, 64)).astype(np.float32), (0, 0), 8.0)[32:-32]
        albedo = np.exp(amount * field / field.std())
        prof = ((glint if shine else np.ones(80))[:, None] * albedo[::4] * np.exp(-0.5 * (x / sigma_px) ** 2)
                + 0.03 * rng.standard_normal((80, 64)))
        w = np.clip(prof - 0.25 * prof.max(axis=1, keepdims=True), 0, None)
        shift = float(((w * x).sum(axis=1) / w.sum(axis=1)).mean())
        dark = np.clip(40 * albedo + rng.normal(0, 1.0, albedo.shape), 0, 255).astype(np.uint8)
        room = cv2.GaussianBlur(dark.astype(np.float32), (0, 0), 0.7)  # as centring_signal gives it
        widths, scales = np.full(80, 2.355 * sigma_px), np.full(80, px_per_mm)
        return (shift, texture_shift_px(points_mm, prof.max(axis=1), widths, scales),
                texture_shift_px(points_mm, room_light_along(room, centres_px), widths, scales))

    def rms(a):
        return math.sqrt(np.mean(np.square(a)))

    plain = np.array([one(0.0, False) for _ in range(20)])
    shiny = np.array([one(0.0, True) for _ in range(20)])
    assert rms(shiny[:, 1]) > 5 * rms(plain[:, 1])  # the peaks alone: the glint as texture
    assert rms(shiny[:, 2]) < 2 * rms(plain[:, 1])
    for shine in (False, True):
        textured = np.array([one(0.25, shine) for _ in range(80)])
        assert 0.5 < rms(textured[:, 2]) / rms(textured[:, 0]) < 2.0, shine


def test_a_glints_lobe_is_found_and_an_albedo_the_room_light_shows_is_not():
    """``glint_lobes`` on a stripe's peaks falling off toward its ends (a quadratic trend
    in its length, with 3 % noise): a lobe six times over its trend is found, from where it
    is twice the trend to where it is again, whatever the trend does, and nothing else; a
    plain stripe has none; a bright patch of albedo that the room's light shows as well is
    not one, and the same patch without a dark frame is (one frame cannot tell them)."""
    from vision.bias import GLINT_RATIO, glint_lobes

    rng = np.random.default_rng(3)
    u = np.arange(90.0)
    centre = np.column_stack([3.0 * u, 0.5 * u])
    trend = 80 * (1 - ((u - 35) / 70) ** 2)
    bump = np.exp(-0.5 * ((u - 55) / 5.0) ** 2)
    noise = lambda: 1 + 0.03 * rng.standard_normal(len(u))  # noqa: E731
    glint = glint_lobes(centre, trend * (1 + 5 * bump) * noise())
    assert glint[1 + 5 * bump >= GLINT_RATIO].all()
    assert not glint[1 + 5 * bump < 1.1].any()
    assert not glint_lobes(centre, trend * noise()).any()
    patch = 1 + 2 * bump  # three times the albedo around it
    room = 30 * patch * noise()
    assert not glint_lobes(centre, trend * patch * noise(), room).any()
    assert glint_lobes(centre, trend * patch * noise()).any()
    assert glint_lobes(centre, trend * (1 + 5 * bump) * noise(), 30 * noise()).any()  # the room shows none


def test_blurs_shift_where_a_stripes_light_changes_along_it_is_foreseen():
    """Blur mixes into each centre the light of its neighbours across the generator; on a
    stripe oblique to the generator whose light fades along it (as toward a beam's limbs)
    the brighter side weighs more and the centre moves along the generator. A straight
    stripe, oblique (g . t = 0.4), its light changing across the generator as a shaded
    cylinder's does, blurred by 2.5 px: the shift ``vision.bias.blur_slope_px`` foresees from the
    blurred stripe's peaks and the blur's variance is within a factor of two of the real
    one (blurred centres less sharp ones) and in its sense (the exact one here is 1.19 times
    it, ``1 / (1 - (g . t)^2)``)."""
    from vision.bias import blur_slope_px
    from vision.profiles import centroid_along

    h, w, sigma = 240, 320, 2.5
    c = np.array([w / 2 + 0.3, h / 2 - 0.2])
    g = np.array([0.0, 1.0])  # the generator's image direction
    t = np.array([math.sqrt(1 - 0.4 ** 2), 0.4])  # the stripe's, g . t = 0.4
    n = np.array([-t[1], t[0]])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    across = (xs - c[0]) * n[0] + (ys - c[1]) * n[1]
    # Shading varies around the beam, not along it: across the generator only.
    sharp = (200.0 * np.exp(0.03 * (xs - c[0])) / math.e * np.exp(-0.5 * (across / 1.7) ** 2)).astype(np.float32)
    blurred = cv2.GaussianBlur(sharp, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    pts = c + np.arange(-60.0, 61.0)[:, None] * t
    dirs = np.tile(g, (len(pts), 1))
    before = centroid_along(sharp, pts, dirs, 12.0)
    after = centroid_along(blurred, pts, dirs, 12.0)
    moved = (after.points_px - before.points_px) @ g
    foreseen = blur_slope_px(after.points_px, dirs, after.peaks, sigma ** 2)
    middle = slice(10, -10)
    ratio = np.median(moved[middle] / foreseen[middle])
    assert 0.5 < ratio < 2.0, ratio
    assert np.median(np.abs(moved[middle])) > 0.05  # a shift worth foreseeing (px)


def test_a_faint_stripes_centres_are_a_fitted_gaussians_with_less_scatter(monkeypatch):
    """Where the noise governs a stripe's centres (its peak 20 grey levels over 150 of room
    light, the noise 3), each is a Gaussian's fitted to its profile. On a Gaussian stripe
    4 px wide, oblique to the pixels, they scatter about the true line less than the
    centroid's do (0.88 of it in the simulation ``FIT_SNR`` cites: at most 0.95 here); the
    line they give (their mean) is within 1.25 times the Cramer-Rao bound of the stripe's
    light (the simulation's 1.12, and twice the 6 % scatter of a deviation from 150 frames),
    and unbiased. A bright stripe keeps the centroid."""
    import vision.profiles as vs

    h, w, width, sigma_n = 160, 220, 4.0, 3.0
    c = np.array([w / 2 + 0.31, h / 2 - 0.17])
    t = np.array([math.cos(math.radians(23.0)), math.sin(math.radians(23.0))])
    n = np.array([-t[1], t[0]])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    across = (xs - c[0]) * n[0] + (ys - c[1]) * n[1]
    s = width / 2.355
    stripe = np.exp(-0.5 * (across / s) ** 2)
    pts = c + np.arange(-60.0, 61.0)[:, None] * t
    dirs = np.tile(n, (len(pts), 1))
    # The bound on the line's offset: each pixel's information is the light's slope across
    # the stripe squared over the noise's variance, over the length the profiles span.
    along = np.abs((xs - c[0]) * t[0] + (ys - c[1]) * t[1]) <= 61
    bound = 1 / math.sqrt(((20.0 * across / s ** 2 * stripe) ** 2)[along].sum() / sigma_n ** 2)
    rng = np.random.default_rng(3)

    def errors(peak, fit, frames):  # (frames, points) errors across the true line, px
        monkeypatch.setattr(vs, "FIT_SNR", vs.FIT_SNR if fit else 0.0)
        out = []
        for _ in range(frames):
            frame = np.clip(np.rint(150.0 + peak * stripe + sigma_n * rng.standard_normal((h, w))), 0, 255)
            out.append((vs.centroid_along(frame.astype(np.float32), pts, dirs, 8.0).points_px - c) @ n)
        return np.array(out)

    state = rng.bit_generator.state
    fitted = errors(20.0, True, 150)
    rng.bit_generator.state = state
    centroid = errors(20.0, False, 150)
    assert fitted.std() <= 0.95 * centroid.std(), (fitted.std(), centroid.std())
    lines = fitted.mean(axis=1)
    assert lines.std() <= 1.25 * bound, (lines.std(), bound)
    assert abs(lines.mean()) < 3 * lines.std() / math.sqrt(len(lines))
    state = rng.bit_generator.state
    bright = errors(200.0, True, 2)
    rng.bit_generator.state = state
    np.testing.assert_array_equal(bright, errors(200.0, False, 2))


@pytest.fixture(scope="module")
def exposures(small_rig):
    """One scene's noise-free radiance with the projectors on and off: the stripes' light
    scaled by a gain gives them brighter or fainter, as exposure or gain would."""
    from vision.render import render_radiance
    from vision.rigs import misaligned_beam

    rng = np.random.default_rng(9)
    scene = small_rig.scene(tuple(misaligned_beam(small_rig, lab, rng, max_tilt_deg=4, max_shift_mm=10)
                                  for lab in ("L", "K")))
    return small_rig, scene, render_radiance(scene), render_radiance(scene, frozenset())


@pytest.mark.parametrize("gain, want", [(3.0, "saturated"), (1.0, ""), (0.3, "dim"), (0.08, "faint")])
def test_the_exposure_warning_reads_the_stripes_where_they_are(exposures, gain, want):
    from vision.measure import Pipeline
    from vision.sensor import expose
    from vision.stripes import SATURATED, exposure_of

    rig, scene, on, off = exposures
    radiance = off + (on - off) * gain
    image = expose(radiance, scene.sensor, np.random.default_rng(1))
    m = Pipeline(rig.calibration).measure(image)
    refused = any(not b.found for b in m.beams)
    e = exposure_of(image, m.stripes, refused=refused)
    assert e["warning"].startswith(f"stripes {want}") if want else e["warning"] == "", e
    if want:
        assert "camera.exposure_us" in e["warning"]
    # The saturated share against the noise-free radiance at the same centre points.
    traced = [s for s in m.stripes if s.traced and len(s.centre_px)]
    c = np.rint(np.concatenate([s.centre_px for s in traced])).astype(int)
    truth = float(np.mean(radiance[c[:, 1], c[:, 0]] * 255 >= SATURATED))
    assert abs(e["saturated_share"] - truth) < 0.05
    if want == "dim":
        assert refused  # dim is said only where a beam was refused
        assert exposure_of(image, m.stripes, refused=False)["warning"] == ""


def test_the_blur_bound_is_what_a_stripe_s_spread_exceeds_the_sheet_s():
    """A straight stripe oblique to the generator (cos 0.8): a flat-top sheet 6 px wide with
    soft edges (1 px), integrated over each pixel, then blurred by 0, 1.5 and 2.5 px. With
    the sheet's spread known (its variance on the fine profile, computed here), the bound
    sharp is the sampling's own smoothing alone (a pixel's 1/12 px^2 and the linear
    interpolation's 1/6 at most), and it grows by the blur's variance, within 15 %. The
    whole width taken as blur is many times the sharp bound."""
    from vision.bias import blur_var_bound
    from vision.profiles import centroid_along

    h, w, top, edge, s = 200, 260, 6.0, 1.0, 4
    c = np.array([w / 2 + 0.3, h / 2 - 0.2])
    t = np.array([0.8, 0.6])  # the stripe's direction; the generator's (0, 1): g . n = 0.8
    n = np.array([-t[1], t[0]])
    g = np.array([0.0, 1.0])
    fine = (np.mgrid[0:h * s, 0:w * s].astype(np.float64) + 0.5) / s
    across = (fine[1] - c[0]) * n[0] + (fine[0] - c[1]) * n[1]
    sharp = (200.0 / (1 + np.exp((np.abs(across) - top / 2) / edge))).reshape(h, s, w, s).mean(axis=(1, 3))
    a = np.linspace(-20, 20, 40001)
    p = 1 / (1 + np.exp((np.abs(a) - top / 2) / edge))
    sheet = math.sqrt(float((a * a * p).sum() / p.sum()))
    pts = c + np.arange(-50.0, 51.0)[:, None] * t
    dirs = np.tile(g, (len(pts), 1))
    bounds, widths = [], []
    for blur in (0.0, 1.5, 2.5):
        image = sharp.astype(np.float32)
        if blur:
            image = cv2.GaussianBlur(image, (0, 0), blur, borderType=cv2.BORDER_REPLICATE)
        # The measurement's window: 1.5 widths either side and a pixel, over cos.
        width = 0.8 * float(np.median(centroid_along(image, pts, dirs, 20.0).widths_px))
        spread = centroid_along(image, pts, dirs, (1.5 * width + 1.0) / 0.8).spread_px2
        bounds.append(blur_var_bound(width, sheet, spread, np.ones(len(pts)), 0.8, 0.8))
        widths.append(width)
        if blur:
            assert abs(bounds[-1] - bounds[0] - blur ** 2) <= 0.15 * blur ** 2, (blur, bounds)
    assert bounds[0] >= 1 / 12 and bounds[0] <= 1 / 12 + 1 / 6, bounds  # a pixel, and linear interpolation
    assert blur_var_bound(widths[0], None, spread, np.ones(len(pts)), 0.8, 0.8) > 20 * bounds[0]
