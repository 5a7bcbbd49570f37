"""``trussalign serve``: the station, its REST API and operator page, and the 3-D view."""

from __future__ import annotations

import argparse
import logging
import resource
import signal
import socket
import sys

from app.config import ConfigError, load_config


def free_port(*, with_next: bool = False) -> int:
    """A TCP port free on loopback now (for a station the benches and tests start); with
    ``with_next``, one whose next port is free too (``serve`` puts viser there)."""
    while True:
        port = _bind_free(0)
        if not with_next or port < 65535 and _bind_free(port + 1):
            return port


def _bind_free(port: int) -> int:
    """``port`` (0: any) if it can be bound on loopback now, else 0."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return 0
        return s.getsockname()[1]


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def serve(args: argparse.Namespace) -> int:
    # The arguments, the config and the tokens are checked before the station's modules
    # load (a second or two): a mistake is refused at once.
    from app.api.tokens import TokenError, Tokens

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"trussalign serve: {exc}", file=sys.stderr)
        return 2
    try:
        tokens = Tokens.from_env(config.auth)
    except TokenError as exc:
        print(f"trussalign serve: {exc}", file=sys.stderr)
        return 2
    if bool(args.tls_cert) != bool(args.tls_key):
        print("trussalign serve: --tls-cert and --tls-key go together", file=sys.stderr)
        return 2
    exposed = args.host not in ("127.0.0.1", "localhost", "::1")
    if exposed:
        if tokens.generated_operator:
            print(f"trussalign serve: --host {args.host} exposes the station beyond this machine: set the "
                  "tokens (TRUSSALIGN_OPERATOR_TOKEN, or [auth] in the config) rather than have one generated "
                  "and printed to this screen", file=sys.stderr)
            return 2
        print(f"trussalign: WARNING: the station listens on {args.host}: anyone who reaches it with a token "
              "controls the arms" + ("" if args.tls_cert else "; without --tls-cert/--tls-key the tokens cross "
                                     "the network in clear text"), file=sys.stderr, flush=True)
    import uvicorn

    from serial import SerialException

    from app.api.connections import GuardedServer, QuietRepeats
    from app.api.guard import LOOPBACK_NAMES
    from app.api.main import create_app
    from app.station import Station
    from hardware.camera import CameraError
    from hardware.line import LinkError
    from vision.calibration import CalibrationError

    station = Station(config, viser=(args.host, args.port + 1))
    try:
        station.start()  # on a failure it stops what it had started
    except (CalibrationError, LinkError, CameraError, SerialException, OSError, ValueError) as exc:
        print(f"trussalign serve: cannot start the station: {exc}", file=sys.stderr)
        return 2
    try:
        # The names this station answers to: the address it binds and loopback's (with
        # --host 0.0.0.0 any, unless named), and those named.
        hosts = None if args.host in ("0.0.0.0", "::") and not args.allowed_host else \
            frozenset({args.host, *LOOPBACK_NAMES, *args.allowed_host} - {"0.0.0.0", "::"})
        app = create_app(station, tokens, hosts=hosts)
        where = f"{'https' if args.tls_cert else 'http'}://{args.host}:{args.port}/"
        if tokens.generated_operator:
            print(f"trussalign: operator page at {where}?token={tokens.generated_operator}", flush=True)
            print("  (a generated operator token; set TRUSSALIGN_OPERATOR_TOKEN to choose one)", flush=True)
        else:
            print(f"trussalign: operator page at {where} (add ?token=<your token>)", flush=True)
        print(f"trussalign: calibration page at {where}calibrate (it needs an admin token: "
              f"{'the one set' if tokens.has_admin else 'set TRUSSALIGN_ADMIN_TOKEN or the config [auth]'})", flush=True)
        print(f"trussalign: 3-D scene in the page (viser on 127.0.0.1:{args.port + 1}, through {where}viser/)",
              flush=True)
        print(f"trussalign: API documentation at {where}docs; "
              f"{'simulated station' if config.simulated else 'controller ' + config.serial.url}", flush=True)
        # uvicorn re-raises SIGTERM after its own shutdown; make that a clean exit too,
        # so that the arms are stopped and the port closed below.
        signal.signal(signal.SIGTERM, _interrupt)
        try:
            # JPEGs do not compress: per-message deflate would only burn a core with many viewers.
            # The cap holds a few hundred connections; more descriptors all the same, so that
            # a burst the door has yet to close never runs the process out of them.
            soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
            want = hard if hard != resource.RLIM_INFINITY else 65536
            if soft < want:
                resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            # Connections capped and their headers timed (slowloris), repeated errors said once.
            quiet = QuietRepeats()
            for name in ("asyncio", "uvicorn.error", "trussalign.connections"):
                logging.getLogger(name).addFilter(quiet)
            GuardedServer(uvicorn.Config(app, host=args.host, port=args.port, log_level="warning",
                                         ws_per_message_deflate=False, ssl_certfile=args.tls_cert,
                                         ssl_keyfile=args.tls_key)).run()
        except KeyboardInterrupt:
            pass
    finally:
        station.stop()  # halts the arms, then stops every component in reverse order
        for error in station.stop_errors:
            print(f"trussalign: {error}", file=sys.stderr, flush=True)
        print("trussalign: stopped" + (" (with errors above)" if station.stop_errors else ""), flush=True)
    return 1 if station.stop_errors else 0
