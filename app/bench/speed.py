"""``trussalign bench --speed-against REV``: the pipeline's time per frame, judged against the
budget, and against an earlier version of it, paired.

The target is the work's, not old code's: at most ``BUDGET_MS`` per 1280x1024 frame,
single-threaded, on this machine (the median over the frames of the fastest of ``passes``
runs each). This machine's timings drift by tens of per cent within a minute, so the ratio
to an earlier version, which shows what a change cost, is paired: the earlier ``vision``
package is taken from git (``git archive``, renamed ``vision_base`` so that both load in one
process) and the two pipelines measure the same frames in alternation, three rounds.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np

from app.bench.scenes import station_frames
from vision.measure import Pipeline
from vision.rigs import station_rig

BUDGET_MS = 10.0  # per 1280x1024 frame, single-threaded, on this 2-core machine
ROOT = Path(__file__).resolve().parents[2]


def _base_package(rev: str, into: Path):
    """The ``vision`` package of git revision ``rev``, importable as ``vision_base``.

    Raises:
        ValueError: ``rev`` is not a revision of this repository (git's message).
    """
    done = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "vision"], capture_output=True)
    if done.returncode != 0:
        raise ValueError(f"--speed-against {rev}: {done.stderr.decode().strip() or 'git archive failed'}")
    target = into / "vision_base"
    target.mkdir()
    with tarfile.open(fileobj=BytesIO(done.stdout)) as tar:
        for member in tar.getmembers():
            if member.isfile() and member.name.endswith(".py"):
                text = tar.extractfile(member).read().decode()
                text = re.sub(r"\b(from|import) vision\.", r"\1 vision_base.", text)
                path = target / Path(member.name).relative_to("vision")  # sub-packages kept
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(text)
    for name in [m for m in sys.modules if m == "vision_base" or m.startswith("vision_base.")]:
        del sys.modules[name]  # another revision's, loaded before
    sys.path.insert(0, str(into))
    try:
        import vision_base.calibration as base_calibration
        import vision_base.measure as base_measure
    except Exception as exc:  # a revision from before the pipeline took its present shape
        raise ValueError(f"--speed-against {rev}: its vision package does not load: {exc}") from exc
    finally:
        sys.path.remove(str(into))
    return base_measure, base_calibration


def speed_against(rev: str, *, poses: int = 3, seed: int = 2026, passes: int = 15) -> tuple[str, bool]:
    """Paired time per frame of this pipeline and revision ``rev``'s, radius given and free.

    Returns:
        The table, and whether the time per frame is within ``BUDGET_MS`` in both modes.
    """
    with tempfile.TemporaryDirectory() as tmp:
        base_measure, base_calibration = _base_package(rev, Path(tmp))
        frames = station_frames(station_rig(), np.random.default_rng(seed), poses)
        lines = [f"speed against {rev}: {len(frames)} station frames (4 variants x {poses} poses), the fastest of "
                 f"{passes} runs of each pipeline per frame, in alternation, three rounds; single-threaded.",
                 "", f"{'radius':8s} {'ms now':>8s} {'ms then':>8s} {'ratio median':>13s} {'range':>13s}   "
                 f"target <= {BUDGET_MS:g} ms", "-" * 72]
        ok = True
        for given in (True, False):
            ratios, now_ms, then_ms = [], [], []
            for _ in range(3):
                for frame in frames:
                    radius = frame.rig.beam_radius_mm if given else None
                    try:
                        base_cal = base_calibration.Calibration.from_dict(frame.rig.calibration.to_dict())
                    except Exception as exc:
                        raise ValueError(f"--speed-against {rev}: its pipeline does not take this calibration: "
                                         f"{exc}") from exc
                    pipes = (Pipeline(frame.rig.calibration, radius_mm=radius),
                             base_measure.Pipeline(base_cal, radius_mm=radius))
                    best = [np.inf, np.inf]
                    for i in range(2 * passes):
                        t0 = time.perf_counter()
                        pipes[i % 2].measure(frame.image, frame.dark)
                        best[i % 2] = min(best[i % 2], time.perf_counter() - t0)
                    ratios.append(best[0] / best[1])
                    now_ms.append(1000 * best[0])
                    then_ms.append(1000 * best[1])
            median = float(np.median(ratios))
            met = float(np.median(now_ms)) <= BUDGET_MS
            ok &= met
            lines.append(f"{'given' if given else 'free':8s} {np.median(now_ms):8.2f} {np.median(then_ms):8.2f} "
                         f"{median:12.2f}x {min(ratios):6.2f}-{max(ratios):.2f}x   {'met' if met else 'NOT MET'}")
    return "\n".join(lines), ok
