"""The ``trussalign`` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from vision.calibration import Calibration, CalibrationError
from vision.images import CHANNELS, ImageError, load_image
from vision.measure import METHODS, Pipeline
from vision.planner import Tolerance


def _measure(args: argparse.Namespace) -> int:
    try:
        calibration = Calibration.load(args.calibration)
    except CalibrationError as exc:
        print(f"trussalign measure: {exc}", file=sys.stderr)
        return 2
    if args.radius is not None and not args.radius > 0:
        print(f"trussalign measure: --radius: expected a positive number of mm, got {args.radius}", file=sys.stderr)
        return 2
    shape = (calibration.camera.height, calibration.camera.width)
    dark = None
    if args.dark is not None:
        try:
            dark = load_image(args.dark, shape=shape, channel=args.channel)
        except ImageError as exc:
            print(f"trussalign measure: --dark: {exc}", file=sys.stderr)
            return 2
    try:
        pipeline = Pipeline(calibration, method=args.method, radius_mm=args.radius,
                            region_mm=None if args.region is None else (args.region[:3], args.region[3:]))
    except ValueError as exc:
        print(f"trussalign measure: --{exc}", file=sys.stderr)
        return 2
    status = 0
    for path in args.images:
        try:
            image = load_image(path, shape=shape, channel=args.channel)
        except ImageError as exc:
            print(json.dumps({"image": path, "error": str(exc)}), flush=True)
            status = 2
            continue
        result = pipeline.measure(image, dark).to_json()
        print(json.dumps({"image": path, **result}), flush=True)
    return status


def _plan(args: argparse.Namespace) -> int:
    import numpy as np

    from app.config import ConfigError, load_config
    from app.station import arm_base_poses
    from vision.planner import PlanError, axes_from_measurement, plan, reference_direction

    def fail(msg: str) -> int:
        print(f"trussalign plan: {msg}", file=sys.stderr)
        return 2

    try:
        calibration = Calibration.load(args.calibration)
        config = load_config(args.config)
    except (CalibrationError, ConfigError) as exc:
        return fail(str(exc))
    try:
        text = Path(args.measurement).read_text().strip().splitlines()
        measurement = json.loads(text[0]) if text else None
    except OSError as exc:
        return fail(f"{args.measurement}: cannot read: {exc.strerror}")
    except json.JSONDecodeError as exc:
        return fail(f"{args.measurement}: not a JSON line of trussalign measure: {exc}")
    if not isinstance(measurement, dict):
        return fail(f"{args.measurement}: expected one JSON object (a line of trussalign measure)")
    target = None
    if args.target is not None:
        try:
            target = np.array([float(v) for v in args.target.split(",")])
            if target.shape != (3,):
                raise ValueError
        except ValueError:
            return fail(f"--target: expected X,Y,Z in mm, got {args.target!r}")
    align = config.alignment
    mode = args.mode or align.mode
    try:
        axes = axes_from_measurement(measurement)
        result = plan(axes, mode=mode, hold=args.hold or align.hold,
                      reference=np.array(align.reference) if align.reference else reference_direction(calibration),
                      target_mm=target if target is not None else (np.array(align.target_mm) if align.target_mm else None),
                      limits=config.limits.planner)
    except PlanError as exc:
        return fail(f"{args.measurement}: {exc}")
    print(json.dumps(result.to_json(arm_base_poses(config))))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from app.bench.main import run_bench

    return run_bench(args)


def _sim(args: argparse.Namespace) -> int:
    from app.config import ConfigError, load_config
    from hardware.sim import start_sim_station

    if args.firmware:
        return _sim_firmware(args.firmware)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"trussalign sim: {exc}", file=sys.stderr)
        return 2
    station = start_sim_station(**config.sim.model_dump(), rate_hz=config.camera.rate_hz, tcp_port=args.tcp)
    faults = station.controller.faults
    for name in ("drop_rx", "corrupt_rx", "corrupt_tx", "drop_tx", "delay_s"):
        setattr(faults, name, getattr(args, name))
    faults.lose_next_done = args.lose_next_done
    faults.lose_next_ok = args.lose_next_ok
    faults.stick_next_move = args.stick_next_move
    faults.disconnect_mid_move = args.disconnect_mid_move
    faults.restart_mid_move = args.restart_mid_move
    print(f"simulated controller on {station.port}" + (f" and socket://127.0.0.1:{args.tcp}" if args.tcp else "")
          + f" (protocol 3, boot {station.controller.boot}, arms {config.sim.arm_kind})", flush=True)
    _serve_until_stopped()
    station.close()
    return 0


def _serve_until_stopped() -> None:
    """Until Ctrl-C or SIGTERM."""
    import signal
    import threading

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass


def _sim_firmware(kind: str) -> int:
    """The reference firmware's build on a pty, until Ctrl-C (its pins file in a temporary
    folder: the mechanism starts off its reference switches, so HOME first)."""
    import tempfile

    from hardware.boards import Board, BuildError, build

    try:
        builds = build()
        with tempfile.TemporaryDirectory() as tmp:
            board = Board(kind, builds, Path(tmp) / "pins.bin")
            print(f"reference firmware ({kind} build) on {board.url}; pins in {board.pins_path}", flush=True)
            _serve_until_stopped()
            board.close()
    except BuildError as exc:
        print(f"trussalign sim: {exc}", file=sys.stderr)
        return 2
    return 0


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
                                  tolerance=load_config(args.config).alignment.tolerance if args.config else Tolerance())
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
    except (CalibrationRefused, CalibrationError, ImageError) as exc:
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


def _serve(args: argparse.Namespace) -> int:
    from app.serve import serve

    return serve(args)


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="trussalign",
        description="Structured-light station that brings two cylindrical beams onto one common axis.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    v = sub.add_parser(
        "serve",
        help="run the station: operator page, REST API and 3-D view (the simulated station by default)",
        description=("Start the station (with no config: the simulated station, over a real pseudo-terminal), "
                     "the operator page and REST API on --port, and the 3-D view through the same port "
                     "(viser itself on loopback, --port + 1). Prints the page's URL with a generated operator "
                     "token unless one is set. Ctrl-C stops the arms' motion and closes the serial line and "
                     "the camera. Binding to an address other than loopback needs the tokens set (none "
                     "generated and printed) and warns without --tls-cert/--tls-key."),
    )
    v.add_argument("--config", metavar="STATION.toml", help="station config (default: the simulated station)")
    v.add_argument("--host", default="127.0.0.1", help="address to bind (default: loopback only)")
    v.add_argument("--port", type=int, default=8000, help="port of the page and API (default 8000; viser: port + 1)")
    v.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                   help="a name the station is reached by, besides the address it binds (repeatable); requests "
                        "for any other Host are refused (DNS rebinding); default with --host 0.0.0.0: any")
    v.add_argument("--tls-cert", metavar="CERT.pem", help="serve HTTPS with this certificate (with --tls-key)")
    v.add_argument("--tls-key", metavar="KEY.pem", help="the certificate's private key")
    v.set_defaults(func=_serve)

    m = sub.add_parser(
        "measure",
        help="measure beam axes in images",
        description=(
            "Measure every beam of the calibration in each image and print one JSON object per "
            "image (JSON Lines), in the order given. Exit status 0 when every image was read, 2 otherwise."
        ),
    )
    m.add_argument("--calibration", required=True, metavar="CAL.json", help="calibration file (camera and light planes)")
    m.add_argument("--dark", metavar="DARK.png", help="the same view with the projectors off; subtracted first")
    m.add_argument("--method", choices=METHODS, default="fit",
                   help="fit: robust cylinder fit (default); corners: the 1988 thesis' corner method")
    m.add_argument("--radius", type=float, metavar="MM", help="the beams' radius when known; the fit then holds it fixed")
    m.add_argument("--region", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                   help="the box (camera frame, mm) the beams' middles lie in: a cylinder elsewhere is not one of "
                        "them (it decides between cylinders the stripes fit)")
    m.add_argument("--channel", choices=CHANNELS, default="grey",
                   help="grey (default), or the colour of the line lasers: a colour camera's red, green or blue "
                        "channel, on which the stripes are measured")
    m.add_argument("images", nargs="+", metavar="IMAGE", help="frames with the projectors on")
    m.set_defaults(func=_measure)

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

    p = sub.add_parser(
        "plan",
        help="plan the moves that make two measured beams coaxial",
        description=("Read one line of trussalign measure output and print the plan: "
                     '{"mode": ..., "steps": [...], "predicted": {"angle_deg": ..., "offset_mm": ...}}. '
                     "Steps are in the camera frame; each carries the same move in its arm's base frame "
                     "(from the station config's hand-eye transforms). Exit status 2 when a beam was not found."),
    )
    p.add_argument("--calibration", required=True, metavar="CAL.json", help="calibration file (the reference direction is its planes' common normal)")
    p.add_argument("--measurement", required=True, metavar="M.json", help="one line of trussalign measure output")
    p.add_argument("--config", metavar="STATION.toml", help="station config: limits, alignment, arms")
    p.add_argument("--mode", choices=("reference", "hold"), help="reference: the 1988 procedure; hold: one beam stays (default from the config: hold)")
    p.add_argument("--hold", metavar="LABEL", help="the beam that stays in hold mode (default from the config: K)")
    p.add_argument("--target", metavar="X,Y,Z", help="a point of the alignment line, mm (reference mode; default halfway between the beams)")
    p.set_defaults(func=_plan)

    b = sub.add_parser(
        "bench",
        help="accuracy and speed on rendered scenes",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=BENCH_HELP,
    )
    b.add_argument("--set", dest="sets", action="append", choices=("thesis", "station", "stress"),
                   help="scene set to run (repeatable; default: thesis and station); stress: dirt, glints, blur, "
                        "low contrast, distractors and more at three strengths, with gross errors and sigma coverage")
    b.add_argument("--calibration", metavar="CAL.json",
                   help="also bench this rig: beams posed across its light planes, rendered with its camera")
    b.add_argument("--poses", type=int, default=8, help="random poses per variant of the station set (default 8)")
    b.add_argument("--seed", type=int, default=2026, help="seed of the random poses and noise")
    b.add_argument("--repeat", type=int, default=5, help="timed runs per frame; the median is kept (default 5)")
    b.add_argument("--camera", action="store_true",
                   help="bench the cameras instead: the station's camera paths on the simulated cameras (rate, drops, "
                        "every measured frame's lighting judged from its pixels), GenICam cameras through their "
                        "libraries' emulations (rate, trigger to frame, lost frames, jitter)")
    b.add_argument("--config", metavar="STATION.toml",
                   help="--camera: also bench this station config's camera ([camera] source)")
    b.add_argument("--loop", action="store_true",
                   help="bench the approval loop in auto mode: steps to coaxial from seeded starts, hold and reference modes")
    b.add_argument("--serve", action="store_true",
                   help="bench trussalign serve: capture-to-client latency and frame rate with 20 viewers on the stream")
    b.add_argument("--safety", action="store_true",
                   help="bench the e-stop and the station's faults against a served simulated station "
                        "(latency alone and under abuse, lost e-stop byte, camera loss, NaN config, release race)")
    b.add_argument("--firmware", action="store_true",
                   help="bench the reference firmware's AVR build under simavr: flash and RAM, the e-stop byte to the "
                        "last step edge, a silent host to the heartbeat's alarm")
    b.add_argument("--calibration-check", action="store_true",
                   help="follow the calibration procedure on rendered views of three rigs (the station, a wide-angle "
                        "one with strong distortion, a circle grid with a red laser on a colour camera as JPEG) and "
                        "compare with the truth: 8 and 12 poses per plane, lit views alone, predicted sigma against "
                        "the observed error")
    b.add_argument("--draws", type=int, default=2,
                   help="--calibration-check: draws per rig (seeds --seed, --seed + 1, ...; default 2)")
    b.add_argument("--starts", type=int, default=20, help="seeded starts per mode for --loop (default 20)")
    b.add_argument("--speed-against", metavar="REV",
                   help="time the pipeline per frame against git revision REV's (both loaded in one process, the "
                        "same station frames in alternation), radius given and free; target at most 10 ms a "
                        "1280x1024 frame, single-threaded")
    b.add_argument("--markdown", metavar="FILE.md",
                   help="also write what the bench prints to this Markdown file, under the command and the machine "
                        "(the tables in docs/ are made this way)")
    b.set_defaults(func=_bench)

    s = sub.add_parser(
        "sim",
        help="run the simulated controller on a pseudo-terminal, with optional faults",
        description=("Start the simulated station's controller (two arms holding beams L and K) on a "
                     "pseudo-terminal, print its path, and serve until Ctrl-C. Any pyserial client can "
                     "open the path as it would /dev/ttyUSB0. Faults can be switched on for testing."),
    )
    s.add_argument("--config", metavar="STATION.toml", help="station config (its [sim] section is used)")
    s.add_argument("--firmware", choices=("host", "avr"),
                   help="run the reference firmware instead: its host build, or its AVR build under simavr "
                        "(built with make; Debian: gcc-avr avr-libc libsimavr-dev libelf-dev)")
    s.add_argument("--tcp", type=int, metavar="PORT", help="also serve on socket://127.0.0.1:PORT")
    s.add_argument("--drop-rx", type=float, default=0.0, metavar="P", help="probability a received line loses a byte")
    s.add_argument("--corrupt-rx", type=float, default=0.0, metavar="P", help="probability a received line has a bit flipped")
    s.add_argument("--corrupt-tx", type=float, default=0.0, metavar="P", help="probability a sent line has a bit flipped")
    s.add_argument("--drop-tx", type=float, default=0.0, metavar="P", help="probability a sent line is lost")
    s.add_argument("--delay-s", type=float, default=0.0, metavar="S", help="delay added to every reply")
    s.add_argument("--lose-next-done", action="store_true", help="drop the first done line")
    s.add_argument("--stick-next-move", action="store_true", help="the first motion never finishes")
    s.add_argument("--disconnect-mid-move", action="store_true", help="drop the TCP client halfway through the first motion")
    s.add_argument("--lose-next-ok", action="store_true", help="drop the ok of the first MOVE or MOVETO")
    s.add_argument("--restart-mid-move", action="store_true",
                   help="restart halfway through the first motion (new boot id, outcomes and session lost, "
                        "the port gone and back)")
    s.set_defaults(func=_sim)
    return parser


BENCH_HELP = """\
Render scene sets with the project's renderer, measure them with each method, and print a
table per set. The pipeline sees only the images and the calibration, never the truth.

Sets:
  thesis   the 1988 rig as published: one 50 mm beam, two broad stripes 137 mm apart near
           940 mm, a 25.4 mm lens with 0.0275 mm pixels at 320x240 and 16 grey levels, the
           beam at the nine Table 1 (ALPHA, BETA) settings.
  station  this project's default station (two beams, four stripes, 1280x1024 wide-angle
           camera with barrel distortion), random misalignments up to 10 deg and 30 mm, in
           four variants: plain, wall behind the beams, strong ambient light with a dark
           frame, and both.

Figures, per method (fit with the radius free, fit with the radius given, corners):
  found      beams measured / beams in the set's frames
  dir mean/max   angle between the measured and the true axis direction, deg
  alpha/beta max (thesis set) worst error of the thesis' two angles, deg
  axis mean/max  distance from each reported axis point to the true axis line, mm
  time median    per-frame time of the whole pipeline (stripe detection included), ms,
                 single-threaded (OpenCV limited to one thread), median over the frames
                 of each frame's median of --repeat runs
"""


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
