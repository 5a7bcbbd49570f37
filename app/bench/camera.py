"""``trussalign bench --camera``: cameras as the station sees them.

1. The station's camera paths on the simulated cameras (1280x1024): the on-demand camera,
   and the free-running one (a queue of 4 buffers, projectors switching 20 ms after the
   command, the station believing 30 ms) alone, with background subtraction, without
   timestamps and on the controller's hardware trigger. Each case serves a station and
   takes its measured frames: the effective rate, the frames dropped per measured one, and
   whether each measured frame carries the lighting it is labelled with, judged from its
   pixels against noise-free renders (``StripeTruth``), never from the labels.
2. GenICam cameras through the libraries' own emulations, where installed: pylon's
   emulated camera serving rendered frames from files (software trigger; free-running at
   30 Hz) and harvesters on the genicam wheel's producer: frame rate, latency from the
   trigger to the frame, frames lost (counter gaps) and the jitter of the frames' spacing.
3. With ``--config FILE``, the config's own camera (``[camera] source``) the same way.

Target (the camera issue): no measured frame whose lighting is not the one it is labelled
with; drops are what the pairing costs, reported, not judged.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from app.bench import table

FRAMES = 24  # measured frames per station case, after the first 3
CLEAN = 0.03  # a frame is clean when it carries its lighting's stripe light to within 3 %


def _station_case(sim: dict, camera: dict, root: Path) -> dict:
    """Serve a simulated station with ``[sim]``/``[camera]`` overrides, take its measured
    frames, and judge each from its pixels."""
    from app.config import StationConfig
    from app.station import Station
    from hardware.sim.camera import StripeTruth

    config = StationConfig.model_validate({"sim": {"seed": 3, **sim}, "projectors": {"latency_ms": 30.0},
                                           "camera": camera})
    frames, arrived, dropped, done = [], [], [], threading.Event()

    def take(m) -> None:
        if len(frames) < FRAMES + 3:
            frames.append(m.frame)
            arrived.append(time.monotonic())
            dropped.append(station.camera.status().get("dropped_total", 0))
        else:
            done.set()

    station = Station(config, root).start()
    try:
        station.frames.subscribe(take)
        if not done.wait(120.0):
            raise RuntimeError(f"the station measured {len(frames)} frames in 120 s")
        truth = StripeTruth(station.sim.scene())
        lit_state = frozenset(config.projectors.enabled)
    finally:
        station.stop()
    frames, arrived = frames[3:], arrived[3:]
    clean = sum(truth.share(f.image, lit_state) > 1 - CLEAN
                and (f.dark is None or abs(truth.share(f.dark, lit_state)) < CLEAN) for f in frames)
    return {"rate": (len(frames) - 1) / (arrived[-1] - arrived[0]),
            "dropped": (dropped[-1] - dropped[3]) / (len(frames) - 1), "clean": clean, "n": len(frames)}


STATION_CASES = (
    # name, [sim], [camera]
    ("on-demand", {}, {}),
    ("free-running", {"camera": "free-running"}, {}),
    ("free-running + dark frames", {"camera": "free-running"}, {"background_subtraction": True}),
    ("  without timestamps", {"camera": "free-running", "camera_timestamps": False}, {"background_subtraction": True}),
    ("  on the hardware trigger", {"camera": "free-running"}, {"background_subtraction": True, "trigger": "hardware"}),
)


def _station_table() -> tuple[str, bool]:
    lines = [["case", "measured/s", "dropped per measured", "labelled as its pixels show"]]
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, sim, camera) in enumerate(STATION_CASES):
            r = _station_case(sim, camera, Path(tmp) / str(k))
            ok &= r["clean"] == r["n"]
            lines.append([name, f"{r['rate']:.1f}", f"{r['dropped']:.1f}", f"{r['clean']}/{r['n']}"])
    return table(lines), ok


def source_figures(source, frames: int = 40) -> dict:
    """Read ``frames`` frames of a raw camera source (after 3 to settle): the frame rate,
    the latency from the software trigger to the frame, frames lost by the counter's gaps,
    and the jitter (standard deviation) of the spacing of the frames' exposure ends."""
    for _ in range(3):
        source.read(timeout_s=5.0)
    got = [source.read(timeout_s=5.0) for _ in range(frames)]
    ends = np.array([f.exposed[1] for f in got])
    spacing = np.diff(ends)
    counters = [f.counter for f in got if f.counter is not None]
    software = getattr(source, "trigger", "free") == "software"
    latency = [(f.exposed[1] - f.exposed[0]) * 1000 for f in got] if software else []
    return {"rate": (len(got) - 1) / (ends[-1] - ends[0]),
            "latency_ms": (float(np.median(latency)), float(np.percentile(latency, 95))) if latency else None,
            "lost": sum(max(0, b - a - 1) for a, b in zip(counters, counters[1:])) if len(counters) == len(got) else None,
            "jitter_ms": float(np.std(spacing) * 1000)}


def _row(name: str, r: dict) -> list[str]:
    lat = r["latency_ms"]
    return [name, f"{r['rate']:.1f}", "-" if lat is None else f"{lat[0]:.1f} / {lat[1]:.1f}",
            "-" if r["lost"] is None else str(r["lost"]), f"{r['jitter_ms']:.2f}"]


SOURCE_HEAD = ["source", "frames/s", "trigger to frame ms (median / 95 %)", "lost (counter gaps)", "spacing jitter ms"]


def _emulated_rows() -> list[list[str]]:
    """Rows for pylon's emulated camera and harvesters' simulated producer, where installed."""
    rows = []
    os.environ.setdefault("PYLON_CAMEMU", "1")
    from hardware.genicam import GenTLCamera, PylonCamera, Settings
    from vision.render import render
    from vision.rigs import misaligned_beam, station_rig

    try:
        import pypylon.pylon  # noqa: F401
    except ImportError as exc:
        rows.append(["pylon emulation", f"not installed ({exc})", "", "", ""])
    else:
        rig, rng = station_rig(), np.random.default_rng(28)
        with tempfile.TemporaryDirectory() as folder:
            for i in range(3):
                beams = tuple(misaligned_beam(rig, lab, rng, max_tilt_deg=4, max_shift_mm=10) for lab in ("L", "K"))
                cv2.imwrite(str(Path(folder) / f"frame{i}.png"), render(rig.scene(beams), rng))
            emulated = {"ImageFileMode": "On", "TestImageSelector": "Off", "ImageFilename": folder}
            size = dict(width=rig.camera.width, height=rig.camera.height)
            for name, trigger, fmt, extra in (
                    ("pylon emulation, software trigger, Mono8", "software", "Mono8", {}),
                    ("pylon emulation, software trigger, Mono12", "software", "Mono12", {}),
                    ("pylon emulation, free-running at 30 Hz", "free", "Mono8",
                     {"AcquisitionFrameRateEnable": "1", "AcquisitionFrameRate": "30"})):
                cam = PylonCamera("", Settings(trigger=trigger, pixel_format=fmt, features={**emulated, **extra},
                                               **size))
                try:
                    rows.append(_row(name, source_figures(cam)))
                finally:
                    cam.close()
    try:
        import genicam
        import harvesters.core  # noqa: F401
    except ImportError as exc:
        rows.append(["harvesters", f"not installed ({exc})", "", "", ""])
    else:
        cti = sorted(Path(genicam.__file__).parent.rglob("*.cti"))
        if cti:
            cam = GenTLCamera("", str(cti[0]), Settings(trigger="free", pixel_format="Mono8"))
            try:
                rows.append(_row("harvesters, genicam's simulated producer, 400x400", source_figures(cam)))
            finally:
                cam.close()
    return rows


def camera_bench(config_path: str | None = None) -> tuple[str, bool]:
    """The tables, and whether every measured frame carried the lighting it was labelled with."""
    import sys

    print("serving the simulated station on each camera path ...", file=sys.stderr, flush=True)
    station, ok = _station_table()
    rows = [SOURCE_HEAD] + _emulated_rows()
    if config_path:
        from app.config import load_config
        from app.station import open_camera

        config = load_config(Path(config_path))
        if config.camera.source in ("sim",) or config.camera.source.startswith("replay:"):
            raise ValueError(f"{config_path}: camera.source is {config.camera.source!r}; --config benches a real camera")
        cam = open_camera(config.camera, config.trigger)
        try:
            rows.append(_row(f"{config.camera.source} ({config_path})", source_figures(cam)))
        finally:
            cam.close()
    text = ("The station's camera paths (simulated cameras, 1280x1024; the free-running one with a queue of 4 and "
            "projectors 20 ms late):\n\n" + station + "\n\nCamera sources (raw frames, as the libraries deliver them):"
            "\n\n" + table(rows))
    return text, ok
