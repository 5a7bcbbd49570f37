"""The ``trussalign`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from app.cli_calibrate import add_parser as add_calibrate_parser
from vision.calibration import Calibration, CalibrationError
from vision.images import CHANNELS, ImageError, load_image
from vision.measure import METHODS, Pipeline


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


def _serve(args: argparse.Namespace) -> int:
    from app.serve import serve

    return serve(args)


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

    add_calibrate_parser(sub)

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
