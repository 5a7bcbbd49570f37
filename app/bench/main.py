"""``trussalign bench``'s dispatcher: which bench the arguments ask for, its table printed
(and written to ``--markdown``), its exit code whether the targets hold."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from app.bench.accuracy import evaluate, format_table
from app.bench.scenes import Frame, rig_from_calibration, station_frames, thesis_frames
from vision.calibration import Calibration, CalibrationError
from vision.rigs import station_rig

def run_bench(args: argparse.Namespace) -> int:
    """Run the bench ``args`` asks for; with ``--markdown FILE`` also write what it printed
    there, under the command that made it and the machine it ran on, so that the tables in
    docs/ are regenerated, never pasted."""
    if not args.markdown:
        return _run_bench(args)
    import contextlib
    import io
    import platform

    out = io.StringIO()

    class Tee(io.TextIOBase):
        def write(self, text: str) -> int:
            sys.__stdout__.write(text)
            return out.write(text)

    with contextlib.redirect_stdout(Tee()):
        code = _run_bench(args)
    command = "trussalign bench " + " ".join(a for a in sys.argv[2:] if a) if sys.argv[1:2] == ["bench"] else "trussalign bench"
    Path(args.markdown).write_text(
        f"# Benchmark tables\n\nMade by `{command}` on {time.strftime('%Y-%m-%d')}, "
        f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}. "
        f"Regenerate them with the same command; do not edit by hand.\n\n```\n{out.getvalue().strip()}\n```\n")
    return code


def _run_bench(args: argparse.Namespace) -> int:
    cv2.setNumThreads(1)
    if args.safety:
        from app.bench.safety import run

        table = run()
        print(table)
        return 0 if " NO" not in table else 1
    if args.calibration_check:
        from app.bench.calibration import calibration_check

        print("rendering and calibrating the calibration-check draws ...", file=sys.stderr, flush=True)
        table, ok = calibration_check(draws=args.draws, seed=args.seed)
        print(table)
        return 0 if ok else 1
    if args.serve:
        from app.bench.serve import serve_bench

        print(serve_bench())
        return 0
    if args.speed_against:
        from app.bench.speed import speed_against

        print(f"timing the pipeline against {args.speed_against} ...", file=sys.stderr, flush=True)
        try:
            table, ok = speed_against(args.speed_against, seed=args.seed)
        except ValueError as exc:
            print(f"trussalign bench: {exc}", file=sys.stderr)
            return 2
        print(table)
        return 0 if ok else 1
    if args.loop:
        from app.bench.loop import loop_bench

        table, ok = loop_bench(args.starts)
        print(table)
        return 0 if ok else 1
    if args.camera:
        from app.bench.camera import camera_bench
        from hardware.camera import CameraError

        try:
            table, ok = camera_bench(args.config)
        except (ValueError, OSError, CameraError) as exc:
            print(f"trussalign bench: {exc}", file=sys.stderr)
            return 2
        print(table)
        return 0 if ok else 1
    if args.firmware:
        from app.bench.firmware import firmware_bench

        print("building the firmware and running its AVR build under simavr ...", file=sys.stderr, flush=True)
        table, ok = firmware_bench()
        print(table)
        return 0 if ok else 1
    rng = np.random.default_rng(args.seed)
    sets = args.sets or (["thesis", "station"] if args.calibration is None else [])
    groups: list[tuple[str, list[Frame]]] = []
    if args.calibration is not None:
        try:
            cal = Calibration.load(args.calibration)
        except CalibrationError as exc:
            print(f"trussalign bench: {exc}", file=sys.stderr)
            return 2
        try:
            rig = rig_from_calibration(cal)
        except ValueError as exc:
            print(f"trussalign bench: {args.calibration}: {exc}", file=sys.stderr)
            return 2
        groups.append((f"calibration {args.calibration}",
                       station_frames(rig, rng, args.poses, set_name="calibration", variants=(("plain", False, None, False),))))
    code = 0
    if "stress" in sets:
        from app.bench.stress import stress_bench

        print("rendering the stress set ...", file=sys.stderr, flush=True)
        table, ok = stress_bench(args.seed)
        print(table)
        code = 0 if ok else 1
        sets = [s for s in sets if s != "stress"]
    for name in sets:
        print(f"rendering the {name} set ...", file=sys.stderr, flush=True)
        frames = thesis_frames(rng) if name == "thesis" else station_frames(station_rig(), rng, args.poses)
        groups.append((name, frames))
    for name, frames in groups:
        rows = evaluate(frames, args.repeat)
        print(f"\n## {name} set: {len(frames)} frames, {frames[0].rig.camera.width}x{frames[0].rig.camera.height}, "
              f"{frames[0].rig.sensor.grey_levels} grey levels\n")
        print(format_table(rows))
    print()
    return code
