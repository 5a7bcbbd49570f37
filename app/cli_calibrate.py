"""``trussalign calibrate``: the camera, the light planes, the check with a bar and the arms'
hand-eye, as the command line runs them (``app.cli`` adds them to its parser)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from vision.calibration import Calibration, CalibrationError
from vision.images import CHANNELS, ImageError, load_image
from vision.planner import Tolerance


def _board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
        if cols < 2 or rows < 2:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected COLSxROWS inner corners, e.g. 9x6, got {text!r}") from None
    return cols, rows


def _charuco(text: str):
    from vision.calibration.targets import Charuco

    name, _, marker = text.partition(":")
    try:
        marker_mm = float(marker)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected DICTIONARY:MARKER_MM, e.g. DICT_4X4_50:22, got {text!r}") from None
    return Charuco(name, marker_mm)


def _target(args: argparse.Namespace):
    """The target the options describe (CalibrationRefused for two at once)."""
    from vision.calibration.targets import CalibrationRefused, Target

    cols, rows = args.board
    if args.circles:
        if getattr(args, "charuco", None):
            raise CalibrationRefused("--circles and --charuco: give one target")
        return Target(args.circles, cols, rows, args.square)
    if getattr(args, "charuco", None):
        return Target("charuco", cols, rows, args.square, charuco=args.charuco)
    return Target("checkerboard", cols, rows, args.square)


def _print_quality(quality: dict, warnings: list[str]) -> None:
    from vision.calibration.quality import coverage_map

    cov = quality["coverage"]
    depth = cov["depth_mm"]
    print(f"coverage of the image by the target's points ({100 * cov['cells_covered']:.0f} % of cells; "
          f"targets at {depth[0]:.0f}-{depth[1]:.0f} mm):", file=sys.stderr)
    for line in coverage_map(cov).splitlines():
        print("  " + line, file=sys.stderr)
    pred = quality.get("predicted")
    if pred:
        print(f"predicted misalignment sigma from the calibration alone (beams {pred['beams'][0]}, "
              f"{pred['beams'][1]} of radius {pred['radius_mm']:g} mm where the stripes were calibrated): "
              f"angle {pred['angle_deg']:.4f} deg, offset {pred['offset_mm']:.4f} mm", file=sys.stderr)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)


def _calibrate(args: argparse.Namespace) -> int:
    from app.config import ConfigError, load_config
    from vision.calibration.calibrate import CalibrationRefused, calibrate_camera, calibrate_planes, camera_prior, camera_quality
    from vision.calibration.sheet import describe_sheet
    from vision.calibration import camera_from_dict
    from vision.calibration.quality import coverage
    from vision.calibration.targets import MIN_CHARUCO_CORNERS

    def fail(msg: str) -> int:
        print(f"trussalign calibrate {args.what}: {msg}", file=sys.stderr)
        return 2

    if args.what == "arms":
        return _calibrate_arms(args, fail)
    if args.what == "verify":
        return _calibrate_verify(args, fail)
    try:
        target = _target(args)
        if args.what == "camera":
            images = [(str(p), load_image(p, channel=args.channel)) for p in args.images]
            result = calibrate_camera(images, target=target, drop=tuple(args.drop))
            for name, err in zip(result.views_used, result.per_view_px):
                print(f"{name}: {err:.3f} px", file=sys.stderr)
            for name, why in result.dropped.items():
                print(f"{name}: left out: {why}", file=sys.stderr)
            for name in result.views_without_target:
                why = (f"fewer than {MIN_CHARUCO_CORNERS} ChArUco corners found" if target.kind == "charuco"
                       else f"no {target.describe()} found")
                print(f"{name}: {why} (not used)", file=sys.stderr)
            print(f"reprojection RMS {result.rms_px:.3f} px over {len(result.views_used)} views; "
                  f"{result.refinement.model_note}", file=sys.stderr)
            print("standard deviations: " + "  ".join(f"{k} {v:.2g}" for k, v in result.sigma.items())
                  + " (px for fx fy cx cy)", file=sys.stderr)
            quality = camera_quality(result)
            quality["coverage"] = coverage(result.camera, result.refinement)
            _print_quality(quality, [])
            Path(args.output).write_text(json.dumps({"units": "mm", "camera": result.camera.to_dict(),
                                                     "quality": quality}, indent=2) + "\n")
            return 0
        # The station's tolerances judge the calibration: read first, refused before any work.
        tolerance = load_config(args.config).alignment.tolerance if args.config else Tolerance()
        data = json.loads(Path(args.camera).read_text())
        camera = camera_from_dict(data, source=args.camera)
        try:
            prior = camera_prior(data, camera)
        except CalibrationRefused as exc:
            return fail(f"{args.camera}: {exc}")
        if prior is None:
            print(f"warning: {args.camera} has no 'quality' (an older camera file): the camera is refined from the "
                  "planes' views alone; run calibrate camera again to give it its own views", file=sys.stderr)
        plane_views = []
        shape = (camera.height, camera.width)
        for spec in args.plane:
            name, _, beam = spec[0].partition(":")
            if not name or not beam:
                return fail(f"--plane: expected NAME:BEAM then its images, got {spec[0]!r}")
            if len(spec) < 2:
                return fail(f"--plane {spec[0]}: no images given")
            views = []
            for path in spec[1:]:
                p = Path(path)
                dark = p.with_name(p.stem + ".dark" + p.suffix)
                if not dark.exists():
                    print(f"{path}: no {dark.name} beside it: target and stripe both taken from the lit view",
                          file=sys.stderr)
                views.append((path, load_image(p, shape=shape, channel=args.channel),
                              load_image(dark, shape=shape, channel=args.channel) if dark.exists() else None))
            plane_views.append((name, beam, views))
        result = calibrate_planes(camera, plane_views, target=target, prior=prior,
                                  circle_radius_mm=float((data.get("quality") or {}).get("circle_radius_mm", 0.0)),
                                  beam_radius_mm=args.beam_radius,
                                  tolerance=tolerance)
        for fit in result.planes:
            q = result.quality["planes"][fit.plane.name]
            print(f"plane {fit.plane.name} ({fit.plane.beam}): {fit.poses} poses, {fit.inliers}/{fit.points} points; "
                  f"refined with the camera: RMS {q['rms_mm']:.3f} mm; {describe_sheet(fit.plane)}", file=sys.stderr)
            for problem in fit.problems:
                print(f"  {problem} (not used)", file=sys.stderr)
        ref = result.refinement
        for name, why in ref.dropped.items():
            print(f"{name}: left out: {why}", file=sys.stderr)
        print(f"joint refinement: {len(ref.views)} views, target RMS {ref.target_rms_px:.3f} px, "
              f"distortion {ref.model}", file=sys.stderr)
        _print_quality(result.quality, result.warnings)
        result.calibration.save(args.output)
        return 0
    except (CalibrationRefused, CalibrationError, ConfigError, ImageError) as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"{exc.filename}: {exc.strerror}")
    except json.JSONDecodeError as exc:
        return fail(f"{args.camera}: not valid JSON: {exc}")


def _calibrate_verify(args: argparse.Namespace, fail) -> int:
    """Measure a straight bar across every plane in several poses; print the health figures."""
    from vision.calibration.verify import verify

    try:
        calibration = Calibration.load(args.calibration)
        shape = (calibration.camera.height, calibration.camera.width)
        frames = []
        for path in args.images:
            p = Path(path)
            dark = p.with_name(p.stem + ".dark" + p.suffix)
            frames.append((path, load_image(p, shape=shape, channel=args.channel),
                           load_image(dark, shape=shape, channel=args.channel) if dark.exists() else None))
        report = verify(calibration, frames, radius_mm=args.radius)
    except (CalibrationError, ImageError, ValueError) as exc:
        return fail(str(exc))
    for pose in report.poses:
        if not pose.found:
            print(f"{pose.name}: not measured: {pose.reason}", file=sys.stderr)
            continue
        radius = "".join(f", radius {lab} {e:+.3f} mm" for lab, e in (pose.radius_error_mm or {}).items())
        verdict = "FAILED: " + "; ".join(pose.failed) if pose.failed else "ok"
        print(f"{pose.name}: angle {pose.angle_deg:.4f} deg (sigma {pose.angle_sigma_deg:.4f}), offset "
              f"{pose.offset_mm:.4f} mm (sigma {pose.offset_sigma_mm:.4f}){radius}: {verdict}", file=sys.stderr)
    summary = report.summary()
    print(json.dumps(summary))
    if not report.healthy:
        print("calibration check FAILED: the straight bar does not measure straight"
              + (" and of its radius" if args.radius else "") + " within what the calibration claims; calibrate "
              "again (a plane or the camera may have moved)" if report.measured else
              "calibration check: the bar was measured in no image", file=sys.stderr)
        return 1
    return 0


def _calibrate_arms(args: argparse.Namespace, fail) -> int:
    """Ask the running station (``trussalign serve``) to calibrate an arm; print its config lines."""
    import os
    import urllib.error
    import urllib.request

    token = args.token or os.environ.get("TRUSSALIGN_ADMIN_TOKEN", "")
    if not token:
        return fail("an admin token is needed: --token or TRUSSALIGN_ADMIN_TOKEN")
    url = f"{args.url.rstrip('/')}/api/v1/calibration/arms/{args.arm}"
    req = urllib.request.Request(url, method="POST", headers={"Authorization": f"Bearer {token}"})
    try:
        with urllib.request.urlopen(req, timeout=300) as resp:
            result = json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        detail = exc.read().decode(errors="replace")
        try:
            detail = json.loads(detail)["detail"]
        except (ValueError, KeyError):
            pass
        return fail(f"{url}: {exc.code}: {detail}")
    except urllib.error.URLError as exc:
        return fail(f"{url}: {exc.reason} (is trussalign serve running?)")
    print(f"# hand-eye of arm {args.arm}: residuals {result['rms_deg']:.4f} deg, {result['rms_mm']:.3f} mm "
          f"over {result['moves']} moves", file=sys.stderr)
    print(f"[arms.{args.arm}]\nrotvec_deg = {[round(v, 6) for v in result['rotvec_deg']]}\n"
          f"translation_mm = {[round(v, 4) for v in result['translation_mm']]}")
    return 0


def _add_board(parser: argparse.ArgumentParser) -> None:
    """The target's options, the same for every calibration step."""
    parser.add_argument("--board", type=_board, required=True, metavar="COLSxROWS",
                        help="a checkerboard's inner corners, or with --circles the circles per row and the rows, "
                             "as OpenCV counts them")
    parser.add_argument("--square", type=_positive_mm, required=True, metavar="MM",
                        help="a checkerboard's square; a symmetric grid's centre spacing; an asymmetric grid's "
                             "spacing between rows (centres in a row twice that apart: centre (row i, column j) "
                             "at ((2j + i mod 2) MM, i MM), OpenCV's convention)")
    parser.add_argument("--circles", choices=("symmetric", "asymmetric"),
                        help="the target is a grid of dark circles on white (symmetric: rows of circles one above "
                             "the other; asymmetric: every other row offset by half a spacing)")


def _positive_mm(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive length in mm, got {text!r}")
    return value



def add_parser(sub) -> None:
    """``calibrate`` and its four steps, on the command line's subparsers."""
    c = sub.add_parser("calibrate", help="calibrate the camera and the light planes from images")
    csub = c.add_subparsers(dest="what", required=True)
    cc = csub.add_parser(
        "camera", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="camera intrinsics and distortion from images of a checkerboard, ChArUco board or circle grid",
        description=("Calibrate the camera and write the 'camera' part of a calibration file, with its quality "
                     "(the fit's covariance, which 'calibrate planes' takes on).\n\nImages to take: 15 to 30 "
                     "views of a flat target filling a good part of the image, tilted by 20 to 60 deg in "
                     "different directions, at several distances, reaching the image corners; sharp, evenly lit, "
                     "the whole target in view (with a ChArUco board, --charuco, part of it is enough: take it "
                     "into the corners). OpenCV's (Zhang's) calibration starts it; a joint refinement then "
                     "chooses the distortion model the views support (k3 only when they reach the image "
                     "corners), fits circle centres where their images centre, and leaves out views that "
                     "disagree (named). Printed: each view's error, the standard deviations, a map of where "
                     "the target's points fell (. none, 1-9 more)."))
    _add_board(cc)
    cc.add_argument("--charuco", type=_charuco, metavar="DICTIONARY:MARKER_MM",
                    help="the board is a ChArUco board (OpenCV's layout: COLS+1 x ROWS+1 squares, the one at "
                         "the top left black) with markers of this dictionary and side, e.g. DICT_4X4_50:22; "
                         "views that show only part of it count")
    cc.add_argument("--channel", choices=CHANNELS, default="grey",
                    help="grey (default), or the channel of a colour camera's images to read")
    cc.add_argument("--drop", action="append", default=[], metavar="IMAGE", help="leave this view out (repeatable)")
    cc.add_argument("-o", "--output", required=True, metavar="camera.json")
    cc.add_argument("images", nargs="+", metavar="IMAGE")
    cc.set_defaults(func=_calibrate)
    cp = csub.add_parser(
        "planes", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="the light planes, each from its stripe on the target at three or more poses, refined with the camera",
        description=("Calibrate light planes (any number; a beam needs two to be measured) and write a "
                     "calibration file with its quality.\n\nImages to take, per projector: the target (a "
                     "checkerboard or a circle grid) where that projector's stripe crosses it, at three or more "
                     "poses (eight or more: different depths and tilts, where the beams are measured), with "
                     "only that projector on (NAME.EXT) and, best, with it off (NAME.dark.EXT beside it: the "
                     "target is found on it, the stripe on the difference). Without the dark view both come "
                     "from the lit one (the stripe painted out to find the target; docs/calibration.md gives "
                     "what that costs). Let the stripe run across the target's white: it is measured there, "
                     "clear of the marks. Images in any format OpenCV reads; a colour camera's lasers with "
                     "--channel. The camera, every target pose and the planes are then refined together (the "
                     "camera file's covariance as the camera's prior), and the calibration's uncertainty is "
                     "carried to the misalignment the station acts on: printed, stored in the file's "
                     "'quality', and a warning with the views to add when it exceeds a third of the "
                     f"tolerances ({Tolerance.angle_deg:g} deg, {Tolerance.offset_mm:g} mm; --config: the "
                     "station's). Repeat --plane for each projector:\n"
                     "  --plane L1:L l1_a.png l1_b.png l1_c.png --plane L2:L l2_a.png ..."))
    cp.add_argument("--camera", required=True, metavar="camera.json", help="from trussalign calibrate camera")
    _add_board(cp)
    cp.add_argument("--plane", action="append", nargs="+", required=True, metavar="NAME:BEAM IMAGE",
                    help="a plane's name, its beam's label, and its images (repeatable)")
    cp.add_argument("--channel", choices=CHANNELS, default="grey",
                    help="grey (default), or the lasers' colour channel of a colour camera (target and stripe "
                         "are both read on it)")
    cp.add_argument("--beam-radius", type=_positive_mm, default=25.0, metavar="MM",
                    help="the beams' radius, for the predicted misalignment sigma (default 25)")
    cp.add_argument("--config", metavar="STATION.toml", help="station config: its [alignment] tolerances judge "
                    "the calibration (default: the defaults')")
    cp.add_argument("-o", "--output", required=True, metavar="calibration.json")
    cp.set_defaults(func=_calibrate)

    cv = csub.add_parser(
        "verify", help="check a calibration with a straight reference bar of known radius (every morning)",
        description=("Measure a straight reference bar laid across every light plane (both beams' planes) in "
                     "several poses (IMAGE, and IMAGE.dark.EXT beside it when taken). A straight bar is one axis: "
                     "the part each beam's planes see must measure coaxial with the other's, and of the bar's "
                     "radius. Prints per pose the angle and offset between the parts with their standard "
                     "deviations (the measurement's and the calibration's own), the radius errors (--radius), "
                     "then a JSON summary: the worst figures and their spread between poses. Exit status 1 "
                     "when a pose is off by more than 4 sigma (its radius: and 0.2 %): calibrate again."))
    cv.add_argument("--calibration", required=True, metavar="CAL.json")
    cv.add_argument("--radius", type=_positive_mm, metavar="MM", help="the bar's radius")
    cv.add_argument("--channel", choices=CHANNELS, default="grey", help="grey (default) or a colour channel")
    cv.add_argument("images", nargs="+", metavar="IMAGE")
    cv.set_defaults(func=_calibrate)

    ca = csub.add_parser(
        "arms", help="an arm's base frame in camera coordinates (hand-eye), on the running station",
        description=("Ask the running station (trussalign serve) to command known moves to one arm holding its "
                     "beam (rotations of 5 deg about its base axes, translations of 20 mm along them), measure "
                     "the beam before and after each, solve for the base's pose by least squares, put the beam "
                     "back, and use the result at once. Prints the [arms.LABEL] lines for the station config. "
                     "Clear the arm's surroundings first: it moves."))
    ca.add_argument("--arm", required=True, metavar="LABEL")
    ca.add_argument("--url", default="http://127.0.0.1:8000", help="the running station (default %(default)s)")
    ca.add_argument("--token", help="an admin token (default: TRUSSALIGN_ADMIN_TOKEN)")
    ca.set_defaults(func=_calibrate)
