"""The ``trussalign`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vision.calibration import Calibration, CalibrationError
from vision.measure import CHANNELS, METHODS, ImageError, Pipeline, load_image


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
    pipeline = Pipeline(calibration, method=args.method, radius_mm=args.radius)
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
    from app.bench import run_bench

    return run_bench(args)


def _sim(args: argparse.Namespace) -> int:
    import signal
    import threading

    from app.config import ConfigError, load_config
    from hardware.sim import start_sim_station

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
    faults.stick_next_move = args.stick_next_move
    faults.disconnect_mid_move = args.disconnect_mid_move
    print(f"simulated controller on {station.port}" + (f" and socket://127.0.0.1:{args.tcp}" if args.tcp else ""),
          flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    station.close()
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
    from vision.calibrate import Charuco

    name, _, marker = text.partition(":")
    try:
        marker_mm = float(marker)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected DICTIONARY:MARKER_MM, e.g. DICT_4X4_50:22, got {text!r}") from None
    return Charuco(name, marker_mm)


def _calibrate(args: argparse.Namespace) -> int:
    from vision.calibrate import MIN_CHARUCO_CORNERS, CalibrationRefused, calibrate_camera, calibrate_plane
    from vision.calibration import Calibration, camera_from_dict

    def fail(msg: str) -> int:
        print(f"trussalign calibrate {args.what}: {msg}", file=sys.stderr)
        return 2

    if args.what == "arms":
        return _calibrate_arms(args, fail)
    cols, rows = args.board
    try:
        if args.what == "camera":
            images = [(str(p), load_image(p)) for p in args.images]
            result = calibrate_camera(images, cols=cols, rows=rows, square_mm=args.square, drop=tuple(args.drop),
                                      charuco=args.charuco)
            for name, err in zip(result.views_used, result.per_view_px):
                flag = "  <- spoils the fit; consider --drop" if name in result.suspects else ""
                print(f"{name}: {err:.3f} px{flag}", file=sys.stderr)
            for name in result.views_without_board:
                why = (f"fewer than {MIN_CHARUCO_CORNERS} ChArUco corners found" if args.charuco
                       else f"no {cols}x{rows} board found")
                print(f"{name}: {why} (not used)", file=sys.stderr)
            print(f"reprojection RMS {result.rms_px:.3f} px over {len(result.views_used)} views", file=sys.stderr)
            print("standard deviations: " + "  ".join(f"{k} {v:.2g}" for k, v in result.sigma.items())
                  + " (px for fx fy cx cy)", file=sys.stderr)
            Path(args.output).write_text(json.dumps({"units": "mm", "camera": result.camera.to_dict()}, indent=2) + "\n")
            return 0
        camera = camera_from_dict(json.loads(Path(args.camera).read_text()), source=args.camera)
        planes = []
        for spec in args.plane:
            name, _, beam = spec[0].partition(":")
            if not name or not beam:
                return fail(f"--plane: expected NAME:CYLINDER then its images, got {spec[0]!r}")
            views = []
            for path in spec[1:]:
                p = Path(path)
                dark = p.with_name(p.stem + ".dark" + p.suffix)
                if not dark.exists():
                    return fail(f"{path}: its projectors-off image {dark} is missing")
                shape = (camera.height, camera.width)
                views.append((path, load_image(p, shape=shape, channel=args.channel),
                              load_image(dark, shape=shape, channel=args.channel)))
            result = calibrate_plane(camera, views, name=name, beam=beam, cols=cols, rows=rows,
                                     square_mm=args.square)
            print(f"plane {name} ({beam}): {result.poses} poses, {result.inliers}/{result.points} points, "
                  f"RMS {result.rms_mm:.3f} mm", file=sys.stderr)
            planes.append(result.plane)
        Calibration.from_dict(Calibration(camera, tuple(planes)).to_dict(), source=args.output).save(args.output)
        return 0
    except (CalibrationRefused, CalibrationError, ImageError) as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"{exc.filename}: {exc.strerror}")
    except json.JSONDecodeError as exc:
        return fail(f"{args.camera}: not valid JSON: {exc}")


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
    """The checkerboard's options, the same for every calibration step."""
    parser.add_argument("--board", type=_board, required=True, metavar="COLSxROWS",
                        help="inner corners, as OpenCV counts them")
    parser.add_argument("--square", type=float, required=True, metavar="MM", help="side of a square")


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
    m.add_argument("--channel", choices=CHANNELS, default="grey",
                   help="grey (default), or the colour of the line lasers: a colour camera's red, green or blue "
                        "channel, on which the stripes are measured")
    m.add_argument("images", nargs="+", metavar="IMAGE", help="frames with the projectors on")
    m.set_defaults(func=_measure)

    c = sub.add_parser("calibrate", help="calibrate the camera and the light planes from images")
    csub = c.add_subparsers(dest="what", required=True)
    cc = csub.add_parser(
        "camera", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="camera intrinsics and distortion from checkerboard images",
        description=("Calibrate the camera (OpenCV/Zhang, distortion k1 k2 p1 p2 k3) and write the 'camera' part "
                     "of a calibration file.\n\nImages to take: 15 to 30 views of a flat checkerboard filling a "
                     "good part of the image, tilted by 20 to 60 deg in different directions, at several "
                     "distances, reaching the image corners; sharp, evenly lit, the whole board in view "
                     "(with a ChArUco board, --charuco, part of it is enough: take it into the corners). "
                     "Give the light planes' board images too (the NAME.dark.png of 'calibrate planes'): "
                     "they hold the board where the beams are measured (on the calibration check they pin "
                     "the camera better where it matters; README, Calibration, gives the figures). "
                     "Views whose error spoils the fit are pointed out; leave them out with --drop."))
    _add_board(cc)
    cc.add_argument("--charuco", type=_charuco, metavar="DICTIONARY:MARKER_MM",
                    help="the board is a ChArUco board (OpenCV's layout: COLS+1 x ROWS+1 squares, the one at "
                         "the top left black) with markers of this dictionary and side, e.g. DICT_4X4_50:22; "
                         "views that show only part of it count")
    cc.add_argument("--drop", action="append", default=[], metavar="IMAGE", help="leave this view out (repeatable)")
    cc.add_argument("-o", "--output", required=True, metavar="camera.json")
    cc.add_argument("images", nargs="+", metavar="IMAGE")
    cc.set_defaults(func=_calibrate)
    cp = csub.add_parser(
        "planes", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="each light plane from its stripe on the checkerboard at three or more poses",
        description=("Calibrate light planes and write a calibration file (camera and planes).\n\n"
                     "Images to take, per projector: the checkerboard where that projector's stripe crosses it, "
                     "at three or more poses (different depths and tilts; twelve, their boards also given to "
                     "'calibrate camera', is what the calibration check takes; README, Calibration, gives "
                     "what that reaches and what eight reach), with only that projector on "
                     "(NAME.png) and with it off (NAME.dark.png beside it); the board's pose comes from the "
                     "dark image, the stripe from the difference. Let the stripe run across the squares: it "
                     "is measured where it crosses white ones, clear of the black. "
                     "Images in any format OpenCV reads; colour images with --channel. Repeat --plane for each projector:\n"
                     "  --plane L1:L l1_a.png l1_b.png l1_c.png --plane L2:L l2_a.png ..."))
    cp.add_argument("--camera", required=True, metavar="camera.json", help="from trussalign calibrate camera")
    _add_board(cp)
    cp.add_argument("--plane", action="append", nargs="+", required=True, metavar="NAME:CYLINDER IMAGE",
                    help="a plane's name, its beam's label, and its images (repeatable)")
    cp.add_argument("--channel", choices=CHANNELS, default="grey",
                    help="grey (default), or the lasers' colour channel of a colour camera (board and stripe "
                         "are both read on it)")
    cp.add_argument("-o", "--output", required=True, metavar="calibration.json")
    cp.set_defaults(func=_calibrate)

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
                   help="bench the simulated camera instead: frame rate while still, first frame after a move")
    b.add_argument("--loop", action="store_true",
                   help="bench the approval loop in auto mode: steps to coaxial from seeded starts, hold and reference modes")
    b.add_argument("--serve", action="store_true",
                   help="bench trussalign serve: capture-to-client latency and frame rate with 20 viewers on the stream")
    b.add_argument("--safety", action="store_true",
                   help="bench the e-stop and the station's faults against a served simulated station "
                        "(latency alone and under abuse, lost e-stop byte, camera loss, NaN config, release race)")
    b.add_argument("--calibration-check", action="store_true",
                   help="calibrate the station from rendered board images and compare with the truth")
    b.add_argument("--draws", type=int, default=1,
                   help="--calibration-check: draws of board poses and noise (seeds --seed, --seed + 1, ...), "
                        "each draw's figures with their median and worst (default 1)")
    b.add_argument("--plane-poses", type=int, default=12,
                   help="--calibration-check: board poses per light plane (default 12)")
    b.add_argument("--starts", type=int, default=20, help="seeded starts per mode for --loop (default 20)")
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
    s.add_argument("--tcp", type=int, metavar="PORT", help="also serve on socket://127.0.0.1:PORT")
    s.add_argument("--drop-rx", type=float, default=0.0, metavar="P", help="probability a received line loses a byte")
    s.add_argument("--corrupt-rx", type=float, default=0.0, metavar="P", help="probability a received line has a bit flipped")
    s.add_argument("--corrupt-tx", type=float, default=0.0, metavar="P", help="probability a sent line has a bit flipped")
    s.add_argument("--drop-tx", type=float, default=0.0, metavar="P", help="probability a sent line is lost")
    s.add_argument("--delay-s", type=float, default=0.0, metavar="S", help="delay added to every reply")
    s.add_argument("--lose-next-done", action="store_true", help="drop the first done line")
    s.add_argument("--stick-next-move", action="store_true", help="the first motion never finishes")
    s.add_argument("--disconnect-mid-move", action="store_true", help="drop the TCP client halfway through the first motion")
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
