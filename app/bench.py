"""``trussalign bench``: accuracy and speed of the pipeline on rendered scene sets."""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vision.calibration import Calibration, CalibrationError
from vision.geometry import angle_between_deg, distance_to_line, unit
from vision.measure import Pipeline
from vision.render import Beam, Projector, Sensor, render
from vision.rigs import Rig, misaligned_beam, station_rig, thesis_angles_deg, thesis_direction, thesis_rig

# The thesis' Table 1 settings (ALPHA, BETA), degrees.
THESIS_POSES_DEG = ((0, 0), (0, -20), (0, 15), (-10, 0), (5, 0), (5, -8), (-10, -10), (-12, 15), (5, 17))


@dataclass(frozen=True)
class Frame:
    """A rendered frame and the truth it was rendered from."""

    set_name: str
    variant: str
    rig: Rig
    beams: tuple[Beam, ...]
    image: np.ndarray
    dark: np.ndarray | None


def thesis_frames(rng: np.random.Generator) -> list[Frame]:
    rig = thesis_rig()
    frames = []
    for alpha, beta in THESIS_POSES_DEG:
        beams = (rig.beam("L", direction=thesis_direction(alpha, beta)),)
        frames.append(Frame("thesis", f"A{alpha:+d} B{beta:+d}", rig, beams, render(rig.scene(beams), rng), None))
    return frames


STATION_VARIANTS = (
    # name, wall behind the beams, ambient radiance, dark frame given
    ("plain", False, None, False),
    ("wall", True, None, False),
    ("ambient+dark", False, 0.45, True),
    ("wall+ambient+dark", True, 0.45, True),
)


def station_frames(rig: Rig, rng: np.random.Generator, poses: int, *, set_name: str = "station",
                   variants=STATION_VARIANTS, max_tilt_deg: float = 5.0, max_shift_mm: float = 15.0) -> list[Frame]:
    """Random misalignments: each beam tilted up to ``max_tilt_deg`` and shifted up to
    ``max_shift_mm`` on each perpendicular axis, so the two beams differ by up to twice that."""
    frames = []
    labels = list(rig.nominal)
    for name, wall, ambient, dark in variants:
        for _ in range(poses):
            beams = tuple(misaligned_beam(rig, lab, rng, max_tilt_deg=max_tilt_deg, max_shift_mm=max_shift_mm)
                          for lab in labels)
            scene = rig.scene(beams, wall=wall, ambient=ambient)
            image = render(scene, rng)
            dark_img = render(scene, rng, lit=frozenset()) if dark else None
            frames.append(Frame(set_name, name, rig, beams, image, dark_img))
    return frames


def rig_from_calibration(cal: Calibration, *, radius_mm: float = 25.0) -> Rig:
    """A rig that poses one beam across each beam's light planes of a calibration.

    Each beam's nominal axis runs along its planes' mean normal, through the ray of the
    image centre, at the nearest distance (plus 15 %) where every crossing of the axis
    with its planes is seen in the middle 70 % of the image; each projector sits in its
    plane, toward the camera from where the axis crosses it.
    """
    cam = cal.camera
    centre_ray = np.append(cam.undistort(np.array([[cam.width / 2, cam.height / 2]]))[0], 1.0)
    centre_ray = unit(centre_ray)
    projectors, labels, nominal = [], [], {}
    for label in cal.beams:
        planes = cal.planes_of(label)
        n = unit(np.sum([p.normal * np.sign(p.normal @ planes[0].normal) for p in planes], axis=0))

        def pose(distance_mm: float) -> tuple[np.ndarray, np.ndarray]:
            x0 = centre_ray * distance_mm
            mid = np.mean([p.offset_mm / (p.normal @ n) for p in planes])  # mean crossing along n
            x0 = x0 + (mid - n @ x0) * n
            crossings = np.array([x0 + (p.offset_mm - p.normal @ x0) / (p.normal @ n) * n for p in planes])
            return x0, crossings

        for distance in np.geomspace(50.0, 20000.0, 400):
            x0, crossings = pose(distance)
            if (crossings[:, 2] > 0).all():
                uv = cam.project(crossings)
                inside = (np.abs(uv[:, 0] / cam.width - 0.5) < 0.35) & (np.abs(uv[:, 1] / cam.height - 0.5) < 0.35)
                if inside.all():
                    break
        else:
            raise ValueError(f"beam {label!r}: no distance where its light planes' crossings are in view")
        x0, crossings = pose(1.15 * distance)
        nominal[label] = (x0, n)
        for p, crossing in zip(planes, crossings):
            toward = -crossing - ((-crossing) @ p.normal) * p.normal
            projectors.append(Projector(p.name, crossing + 0.6 * toward, p.normal, thickness_mm=1.0, edge_mm=0.4))
            labels.append(label)
    span = max(np.ptp([p.offset_mm for p in cal.planes_of(lab)]) for lab in cal.beams)
    return Rig(
        name="calibration", camera=cam, projectors=tuple(projectors), labels=tuple(labels),
        beam_radius_mm=radius_mm, beam_length_mm=float(span) + 200.0, nominal=nominal,
        sensor=Sensor(), ambient=0.08, wall=None,
    )


@dataclass
class Row:
    set_name: str
    variant: str
    method: str
    found: int = 0
    total: int = 0
    dir_err: list[float] = field(default_factory=list)
    axis_err: list[float] = field(default_factory=list)
    alpha_err: list[float] = field(default_factory=list)
    beta_err: list[float] = field(default_factory=list)
    times_ms: list[float] = field(default_factory=list)


METHOD_ROWS = (("fit", "fit", False), ("fit+radius", "fit", True), ("corners", "corners", False))


def evaluate(frames: list[Frame], repeat: int) -> list[Row]:
    rows: dict[tuple[str, str], Row] = {}
    for frame in frames:
        for row_name, method, give_radius in METHOD_ROWS:
            pipeline = Pipeline(frame.rig.calibration, method=method,
                                radius_mm=frame.rig.beam_radius_mm if give_radius else None)
            times = []
            for _ in range(max(1, repeat)):
                t0 = time.perf_counter()
                m = pipeline.measure(frame.image, frame.dark)
                times.append((time.perf_counter() - t0) * 1000)
            for key in ((frame.variant, row_name), ("all", row_name)):
                row = rows.setdefault(key, Row(frame.set_name, key[0], row_name))
                row.times_ms.append(float(np.median(times)))
                for truth in frame.beams:
                    row.total += 1
                    got = m.beam(truth.label)
                    if not got.found:
                        continue
                    row.found += 1
                    row.dir_err.append(angle_between_deg(truth.direction, got.direction))
                    row.axis_err.extend(distance_to_line(got.axis_points_mm, truth.centre_mm, truth.direction).tolist())
                    if frame.set_name == "thesis":
                        ta, tb = thesis_angles_deg(truth.direction)
                        ga, gb = thesis_angles_deg(got.direction)
                        row.alpha_err.append(abs(ga - ta))
                        row.beta_err.append(abs(gb - tb))
    return list(rows.values())


def _fmt(values: list[float], how: str, digits: int) -> str:
    if not values:
        return "-"
    v = {"mean": np.mean, "max": np.max, "median": np.median}[how](values)
    return f"{v:.{digits}f}"


def format_table(rows: list[Row]) -> str:
    thesis = rows and rows[0].set_name == "thesis"
    head = ["variant", "method", "found", "dir mean", "dir max"]
    if thesis:
        head += ["alpha max", "beta max"]
    head += ["axis mean", "axis max", "ms median"]
    lines = [head]
    for r in sorted(rows, key=lambda r: (r.variant == "all", r.variant, [m[0] for m in METHOD_ROWS].index(r.method))):
        line = [r.variant, r.method, f"{r.found}/{r.total}", _fmt(r.dir_err, "mean", 4), _fmt(r.dir_err, "max", 4)]
        if thesis:
            line += [_fmt(r.alpha_err, "max", 4), _fmt(r.beta_err, "max", 4)]
        line += [_fmt(r.axis_err, "mean", 3), _fmt(r.axis_err, "max", 3), _fmt(r.times_ms, "median", 2)]
        lines.append(line)
    widths = [max(len(l[i]) for l in lines) for i in range(len(head))]
    out = ["  ".join(c.rjust(w) if i >= 2 else c.ljust(w) for i, (c, w) in enumerate(zip(l, widths))) for l in lines]
    out.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(out)


def loop_bench(starts: int = 20, *, speed_mm_s: float = 200.0, speed_deg_s: float = 50.0) -> tuple[str, bool]:
    """The approval loop in auto mode on the simulated station, from seeded misalignments,
    for each alignment mode and each arm kind: cartesian arms (6 degrees of freedom) and
    the 4-axis joint positioner (two tilts, two cross shifts, soft limits; homed first).

    Motions run at ``speed_*`` (ten times the default) to keep the bench short; the
    actuation error stays the default 2 %. Returns the table and whether every start
    became coaxial within the step budget (4 in hold mode, 6 in reference mode).
    """
    import tempfile

    from app.config import StationConfig
    from app.homing import home_arm
    from app.loop import State
    from app.station import Station

    budget = {"hold": 4, "reference": 6}
    lines = ["arms       mode       seed  start deg  start mm  steps  final deg  final mm  result",
             "---------  ---------  ----  ---------  --------  -----  ---------  --------  ------"]
    all_ok = True
    summary = []
    for kind in ("cartesian", "joint"):
        for mode in ("hold", "reference"):
            steps_needed = []
            for seed in range(starts):
                cfg = StationConfig.model_validate({
                    "sim": {"seed": seed, "speed_mm_s": speed_mm_s, "speed_deg_s": speed_deg_s, "arm_kind": kind},
                    "alignment": {"mode": mode}, "loop": {"max_auto_steps": 10}})
                with tempfile.TemporaryDirectory() as tmp:
                    station = Station(cfg, tmp).start()
                    try:
                        loop = station.loop
                        loop.wait_for(lambda l: l.state in (State.PROPOSED, State.ALIGNED, State.FAULT), 60.0)
                        for arm in station.controllers.arms:
                            if not station.controllers.homed(arm):
                                home_arm(arm, loop=loop, controllers=station.controllers, audit=station.audit,
                                         who="bench")
                        loop.set_auto(True, "bench")
                        loop.wait_for(lambda l: l.state in (State.ALIGNED, State.FAULT) or not l.auto, 120.0)
                        history = list(loop.history)
                        state, reason = loop.state, loop.reason
                    finally:
                        station.stop()
                n = len(history)
                ok = state == State.ALIGNED and n <= budget[mode]
                all_ok &= ok
                steps_needed.append(n if ok else None)
                first, last = (history[0]["before"], history[-1]["measured"]) if history else ({}, {})
                lines.append(f"{kind:<9}  {mode:<9}  {seed:>4}  {first.get('angle_deg', float('nan')):>9.3f}  "
                             f"{first.get('offset_mm', float('nan')):>8.2f}  {n:>5}  "
                             f"{last.get('angle_deg', float('nan')):>9.4f}  {last.get('offset_mm', float('nan')):>8.3f}  "
                             f"{'ok' if ok else state.value + ': ' + reason}")
            done = [x for x in steps_needed if x is not None]
            summary.append(f"{kind} arms, {mode}: coaxial within {budget[mode]} steps in {len(done)}/{starts} starts"
                           + (f"; steps median {np.median(done):.0f}, max {max(done)}" if done else ""))
    return "\n".join(lines + [""] + summary), all_ok


async def viewer_clients(url: str, n: int, stop: float) -> None:
    """``n`` stream clients that show (receive and acknowledge) every frame they get."""
    import asyncio

    import websockets

    async def one():
        async with websockets.connect(url, max_size=None) as ws:
            while time.time() < stop:
                await ws.recv()
                await ws.recv()
                await ws.send("ack")

    await asyncio.gather(*(one() for _ in range(n)))


def serve_bench(seconds: float = 8.0, viewers: int = 20) -> str:
    """The served station: capture-to-client latency, and the operator's frame rate with
    ``viewers`` more clients on the stream (each showing every frame it gets)."""
    import asyncio
    import json
    import os
    import subprocess
    import sys

    import websockets

    from app.serve import free_port

    port = free_port()
    env = dict(os.environ, TRUSSALIGN_OPERATOR_TOKEN="bench-operator-token")
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:
        if "API documentation" in line:
            break
    url = f"ws://127.0.0.1:{port}/api/v1/stream?token=bench-operator-token"

    async def client(stop: float, out: list | None):
        async with websockets.connect(url, max_size=None) as ws:
            while time.time() < stop:
                meta = json.loads(await ws.recv())
                await ws.recv()
                if out is not None:
                    out.append((time.time(), (time.time() - meta["timestamp"]) * 1000))
                await ws.send("ack")

    async def run(n_viewers: int):
        # The viewers run in a process of their own, as other people's browsers would.
        crowd = None
        if n_viewers:
            crowd = subprocess.Popen([sys.executable, "-c", (
                "import asyncio, sys, time; from app.bench import viewer_clients; "
                f"asyncio.run(viewer_clients({url!r}, {n_viewers}, time.time() + {seconds + 4.0}))")])
        await asyncio.sleep(2.0)
        stop = time.time() + seconds
        operator: list = []
        await client(stop, operator)
        if crowd is not None:
            crowd.wait(timeout=30)
        fps = (len(operator) - 1) / (operator[-1][0] - operator[0][0])
        return fps, float(np.median([l for _, l in operator])), float(np.percentile([l for _, l in operator], 95))

    def browser(scene: bool) -> str:
        """The page's own latency readout in Debian's Chromium, sampled for ``seconds``."""
        chromium = "/usr/bin/chromium"
        if not os.path.exists(chromium):
            return "n/a (no /usr/bin/chromium)"
        from playwright.sync_api import sync_playwright

        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=chromium, args=[
                "--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync"])
            page = b.new_page(viewport={"width": 1500, "height": 1000})
            page.goto(f"http://127.0.0.1:{port}/?token=bench-operator-token" + ("&scene=1" if scene else ""))
            page.wait_for_timeout(3000)
            values = []
            stop = time.time() + seconds
            while time.time() < stop:
                page.wait_for_timeout(200)
                values.append(float(page.text_content("[data-testid=latency]")))
            b.close()
        return f"{np.median(values):.0f} ms median, {max(values):.0f} ms max"

    try:
        alone = asyncio.run(run(0))
        crowd = asyncio.run(run(viewers))
        page_plain = browser(False)
        page_scene = browser(True)
    finally:
        proc.terminate()
        proc.wait(timeout=15)
    lines = ["clients            operator frames/s   capture-to-client ms (median, p95)",
             "-----------------  -----------------  ------------------------------------",
             f"operator alone     {alone[0]:>17.1f}  {alone[1]:>18.1f} {alone[2]:>8.1f}",
             f"+ {viewers} viewers       {crowd[0]:>17.1f}  {crowd[1]:>18.1f} {crowd[2]:>8.1f}",
             "",
             f"capture to image shown, the page's own readout in Chromium: {page_plain} (the page as it opens), "
             f"{page_scene} with the 3-D scene shown (software WebGL here)"]
    return "\n".join(lines)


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
        from app.bench_safety import run

        table = run()
        print(table)
        return 0 if " NO" not in table else 1
    if args.calibration_check:
        from app.bench_calibration import calibration_check

        print("rendering and calibrating the calibration-check draws ...", file=sys.stderr, flush=True)
        table, ok = calibration_check(draws=args.draws, seed=args.seed)
        print(table)
        return 0 if ok else 1
    if args.serve:
        print(serve_bench())
        return 0
    if args.speed_against:
        from app.bench_speed import speed_against

        print(f"timing the pipeline against {args.speed_against} ...", file=sys.stderr, flush=True)
        try:
            table, ok = speed_against(args.speed_against, seed=args.seed)
        except ValueError as exc:
            print(f"trussalign bench: {exc}", file=sys.stderr)
            return 2
        print(table)
        return 0 if ok else 1
    if args.loop:
        table, ok = loop_bench(args.starts)
        print(table)
        return 0 if ok else 1
    if args.camera:
        from app.bench_camera import camera_bench
        from hardware.camera import CameraError

        try:
            table, ok = camera_bench(args.config)
        except (ValueError, OSError, CameraError) as exc:
            print(f"trussalign bench: {exc}", file=sys.stderr)
            return 2
        print(table)
        return 0 if ok else 1
    if args.firmware:
        from app.bench_firmware import firmware_bench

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
        from app.bench_stress import stress_bench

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
