"""The accuracy bench: each method's direction and axis errors, found counts and times on
a scene set (``trussalign bench``'s default tables)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from app.bench import table
from app.bench.scenes import Frame
from vision.geometry import angle_between_deg, distance_to_line
from vision.measure import Pipeline
from vision.rigs import thesis_angles_deg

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
    return table(lines, left=2)
