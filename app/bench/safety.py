"""``trussalign bench --safety``: the e-stop and the station's faults, against the live
simulated station served as ``trussalign serve`` serves it (a process of its own, HTTP on
loopback, the viewers in another process).

Targets (the safety issue): e-stop answered in 50 ms median and 200 ms at most, alone and
while a viewer uploads decompression bombs, loops on ``/scene.glb`` and 20 more viewers
watch the stream, the move stopped before its next step; with the controller missing the
e-stop byte, the motion still halted within 1 s; camera loss with a proposal open: the
approval refused and ``fault`` within 2 s; 1,100 connections held with their headers never
finished (slowloris): the e-stop as fast, ``/status`` under 250 ms; a NaN in the config refused (422); a release
never clears an e-stop pressed after it began (50 trials). The controllers issue: with a
controller per arm, each confirms the e-stop (the slowest within 200 ms); a controller
that restarts mid-move (its ``ok`` lost too) puts the station in fault, the restart
named, and the motion log shows no motion started twice.
"""

from __future__ import annotations

import json
import os
import random
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from app.serve import free_port

OPERATOR, VIEWER, ADMIN = "bench-operator-token", "bench-viewer-token-1", "bench-admin-token-01"
VIEWER_2, VIEWER_3 = "bench-viewer-token-2", "bench-viewer-token-3"  # more viewers, each its own limits

# Slow arms and small steps: a plan of several steps, each taking about two seconds.
STATION = """
[auth]
tokens = [{{name = "viewer-2", role = "viewer", token = "%s"}}, {{name = "viewer-3", role = "viewer", token = "%s"}}]
[sim]
seed = {seed}
start_tilt_deg = 6.0
start_shift_mm = 15.0
speed_mm_s = 2.0
speed_deg_s = 0.5
{sim}
[sim.faults]
{faults}
[limits]
max_step_deg = 1.0
max_step_mm = 4.0
[loop]
stable_frames = 4
{extra}
""" % (VIEWER_2, VIEWER_3)

# A controller per arm, both arms moving (the 1988 procedure).
PER_ARM = """
[alignment]
mode = "reference"
[arms.L]
controller = "sim://bench-L"
[arms.K]
controller = "sim://bench-K"
"""


class Server:
    """A ``trussalign serve`` process and plain HTTP calls to it."""

    def __init__(self, port: int):
        self.base = f"http://127.0.0.1:{port}/api/v1"
        self.port = port

    def call(self, method: str, path: str, token: str = OPERATOR, body: bytes | None = None,
             content_type: str = "application/json", timeout_s: float = 30.0,
             connection_lost_ok: bool = False) -> tuple[int, dict | None, float]:
        """``(status, JSON body or None, elapsed ms)``; with ``connection_lost_ok`` a connection
        refused or reset is status 0."""
        request = urllib.request.Request(self.base + path, data=body, method=method,
                                         headers={"Authorization": f"Bearer {token}", "Content-Type": content_type})
        t0 = time.perf_counter()
        try:
            with urllib.request.urlopen(request, timeout=timeout_s) as r:
                raw, status = r.read(), r.status
        except urllib.error.HTTPError as exc:
            raw, status = exc.read(), exc.code
        except (urllib.error.URLError, ConnectionError) as exc:
            if not connection_lost_ok:
                raise
            raw, status = str(exc).encode(), 0  # refused or reset: no answer
        elapsed = (time.perf_counter() - t0) * 1000
        try:
            return status, json.loads(raw) if raw else None, elapsed
        except (json.JSONDecodeError, UnicodeDecodeError):
            return status, None, elapsed

    def status(self) -> dict:
        return self.call("GET", "/status")[1]

    def until(self, predicate, timeout_s: float, period_s: float = 0.02):
        """Poll ``/status`` until ``predicate(status)``; the status, or None on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.status()
            if predicate(st):
                return st
            time.sleep(period_s)
        return None

    def proposal(self, timeout_s: float = 30.0) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status, body, _ = self.call("GET", "/proposal")
            if status == 200:
                return body
            time.sleep(0.05)
        return None

    def release(self, timeout_s: float = 20.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.call("POST", "/estop/release")[0] == 200:
                return True
            time.sleep(0.1)
        return False


@contextmanager
def served(seed: int = 1, faults: str = "", extra: str = "", sim: str = "", data_dir: str | None = None):
    port = free_port(with_next=True)  # serve puts viser on the next
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "station.toml"
        config.write_text(f'data_dir = "{data_dir or tmp + "/data"}"\n' + STATION.format(seed=seed, faults=faults, extra=extra,
                                                                         sim=sim.format(tmp=tmp)))
        env = dict(os.environ, TRUSSALIGN_OPERATOR_TOKEN=OPERATOR, TRUSSALIGN_VIEWER_TOKEN=VIEWER,
                   TRUSSALIGN_ADMIN_TOKEN=ADMIN)
        proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--config", str(config), "--port",
                                 str(port)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            said = []
            for line in proc.stdout:
                said.append(line)
                if "API documentation" in line:
                    break
            else:
                raise RuntimeError("trussalign serve did not start:\n" + "".join(said[-10:]))
            threading.Thread(target=proc.stdout.read, daemon=True).start()  # keep its pipe drained
            server = Server(port)
            server.tmp, server.pid = tmp, proc.pid
            deadline = time.monotonic() + 30
            while True:  # the line comes just before uvicorn listens
                try:
                    server.status()
                    break
                except urllib.error.URLError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)
            yield server
        finally:
            proc.terminate()
            proc.wait(timeout=30)


def _bomb() -> bytes:
    """A PNG of a few hundred bytes whose header says 32767 x 32767 pixels."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", 32767, 32767, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 65536, 9)) + \
        chunk(b"IEND", b"")


def _multipart(*parts: tuple[str, str, bytes]) -> tuple[bytes, str]:
    """A multipart form of ``(name, filename, data)`` parts, and its content type."""
    boundary = "trussalign-bench-boundary"
    body = b"".join((f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{filename}\"\r\n"
                     f"Content-Type: application/octet-stream\r\n\r\n").encode() + data + b"\r\n"
                    for name, filename, data in parts)
    return body + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def _calibration_of_small_objects(mib: int = 30) -> bytes:
    """A calibration upload of ``mib`` MiB: valid JSON, made of many small objects (the
    parse's worst case per byte)."""
    item = b'{"a": 1, "b": [1, 2]},'
    n = mib * 2**20 // len(item)
    return b'{"camera": {"filler": [' + item * (n - 1) + b'{"a": 1}]}}'


@contextmanager
def abuse(server: Server, viewers: int = 20):
    """Viewers uploading decompression bombs and 30 MiB calibrations, looping on /scene.glb
    and on the downloads made anew (the frame's PNG, the CSV over the audit log), and
    ``viewers`` stream clients in a process of their own."""
    stop = threading.Event()
    counts: dict[str, dict[int, int]] = {"bomb": {}, "glb": {}, "calibration": {}, "downloads": {}}  # status -> n
    body, ctype = _multipart(("image", "bomb.png", _bomb()))
    big, big_type = _multipart(("image", "bomb.png", _bomb()),
                               ("calibration", "calibration.json", _calibration_of_small_objects()))

    def bombs():
        while not stop.is_set():
            status = server.call("POST", "/measure", VIEWER, body, ctype)[0]
            counts["bomb"][status] = counts["bomb"].get(status, 0) + 1

    def glbs():
        while not stop.is_set():
            status = server.call("GET", "/scene.glb", VIEWER)[0]
            counts["glb"][status] = counts["glb"].get(status, 0) + 1

    def calibrations():
        while not stop.is_set():
            status = server.call("POST", "/measure", VIEWER_2, big, big_type, connection_lost_ok=True)[0]
            counts["calibration"][status] = counts["calibration"].get(status, 0) + 1

    def downloads():
        while not stop.is_set():
            for path in ("/frame.png", "/history.csv?table=audit&limit=100000", "/history?limit=5000"):
                status = server.call("GET", path, VIEWER_3, connection_lost_ok=True)[0]
                counts["downloads"][status] = counts["downloads"].get(status, 0) + 1

    url = f"ws://127.0.0.1:{server.port}/api/v1/stream?token={VIEWER}"
    crowd = subprocess.Popen([sys.executable, "-c", (
        "import asyncio, time; from app.bench.serve import viewer_clients; "
        f"asyncio.run(viewer_clients({url!r}, {viewers}, time.time() + 3600))")])
    threads = [threading.Thread(target=f, daemon=True) for f in (bombs, glbs, calibrations, downloads, downloads)]
    for t in threads:
        t.start()
    time.sleep(2.0)
    try:
        yield counts
    finally:
        stop.set()
        crowd.terminate()
        crowd.wait(timeout=10)
        for t in threads:
            t.join(timeout=30)


@contextmanager
def slowloris(server: Server, held: int = 1100):
    """A client elsewhere on the network (``FLOOD_ADDRESS``; a process of its own, as that
    client's CPU is not the station's) holding up to ``held`` connections, each with its
    request's headers never finished, opening a new one for each the server closes. Yields
    its counts: connections opened, and the most sockets the server held at once."""
    proc = subprocess.Popen([sys.executable, "-c", f"from app.bench.safety import flood; flood({server.port}, {held})"],
                            stdout=subprocess.PIPE, text=True)
    counts = {"opened": 0, "held": 0}
    ready = threading.Event()

    def listen() -> None:
        for line in proc.stdout:
            counts["opened"] = int(line)
            if counts["opened"] >= held:
                ready.set()
        ready.set()

    def sample() -> None:
        while proc.poll() is None:
            counts["held"] = max(counts["held"], sockets_of(server.pid))
            time.sleep(0.05)

    threads = [threading.Thread(target=f, daemon=True) for f in (listen, sample)]
    for t in threads:
        t.start()
    ready.wait(60)
    try:
        yield counts
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        for t in threads:
            t.join(timeout=10)


def flood(port: int, held: int) -> None:
    """The slowloris client (``slowloris``), until killed; prints how many connections it
    has opened, about every 0.2 s."""
    partial = b"GET /api/v1/status HTTP/1.1\r\nHost: station\r\nX-Slow: "
    socks: list[socket.socket] = []
    opened, said = 0, time.monotonic()
    while True:
        socks = [s for s in socks if not _closed(s)]
        while len(socks) < held:
            try:
                s = socket.create_connection(("127.0.0.1", port), timeout=5, source_address=(FLOOD_ADDRESS, 0))
                s.sendall(partial)
            except OSError:
                break
            socks.append(s)
            opened += 1
        if time.monotonic() - said > 0.2:
            print(opened, flush=True)
            said = time.monotonic()
        time.sleep(0.05)


FLOOD_ADDRESS = "127.0.0.2"  # loopback too (all of 127/8), but not the operator's address


def open_files_limit(pid: int) -> int:
    """The descriptors process ``pid`` may hold (its soft limit)."""
    for line in Path(f"/proc/{pid}/limits").read_text().splitlines():
        if line.startswith("Max open files"):
            return int(line.split()[3])
    return 0


def sockets_of(pid: int) -> int:
    """The sockets process ``pid`` holds open now (its descriptors, as the kernel lists them)."""
    try:
        fds = list(Path(f"/proc/{pid}/fd").iterdir())
    except OSError:
        return 0
    count = 0
    for fd in fds:
        try:
            count += os.readlink(fd).startswith("socket:")
        except OSError:
            pass  # closed meanwhile
    return count


def _closed(s: socket.socket) -> bool:
    """Whether the server closed ``s`` (without waiting)."""
    s.setblocking(False)
    try:
        return s.recv(1) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


@contextmanager
def small_filesystem(size_kb: int = 4096):
    """A filesystem of ``size_kb`` (a tmpfs mounted on a temporary folder; mounting needs
    root): its path, or None where it cannot be mounted."""
    with tempfile.TemporaryDirectory() as where:
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", where],
                                 capture_output=True).returncode == 0
        try:
            yield Path(where) if mounted else None
        finally:
            if mounted:
                subprocess.run(["umount", "-l", where], capture_output=True)


def fill(folder: Path) -> Path:
    """Fill ``folder``'s filesystem to the last byte; returns the file that fills it."""
    filler = folder / "filler"
    with open(filler, "wb", buffering=0) as f:
        for size in (1 << 16, 512, 1):  # to the last block
            try:
                while True:
                    f.write(b"\0" * size)
            except OSError:
                pass
    return filler


def full_disk(row) -> None:
    """The audit log's filesystem fills mid-move: the e-stop answered as fast and the move
    stopped, the failure and the lost events named in ``/status``, a release and an approval
    answered with what the disk allows (never a 500), no fault from the frames; once space
    returns, the log writes again and the station measures on, the loss still said."""
    with small_filesystem() as disk:
        if disk is None:
            row("audit log on a full disk", "not run: mounting a small filesystem needs root", "", False)
            return
        with served(seed=6, data_dir=str(disk / "data")) as server:
            p = server.proposal()
            status, body, _ = server.call("POST", f"/proposal/{p['id']}/approve") if p else (0, None, 0)
            move_id = body["move_id"] if status == 202 else None
            deadline = time.monotonic() + 10
            while move_id and server.call("GET", f"/moves/{move_id}")[1]["state"] != "executing" \
                    and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.5)
            filler = fill(disk)
            code, _, estop_ms = server.call("POST", "/estop", VIEWER)
            time.sleep(2.5)  # longer than a step
            move = server.call("GET", f"/moves/{move_id}")[1] if move_id else {}
            audit = server.status()["audit"]
            row("audit log on a full disk: e-stop", f"HTTP {code} in {estop_ms:.0f} ms, move {move.get('state')}",
                "50/200", code == 200 and estop_ms <= 200 and move.get("state") == "cancelled")
            row("  the loss said in /status", f"writing {audit['writing']}, {audit['lost']} lost"
                f"{', path named' if str(disk) in audit['error'] else ''}", "said",
                not audit["writing"] and audit["lost"] >= 1 and str(disk) in audit["error"])
            time.sleep(0.6)  # past the release hold-off
            released = server.call("POST", "/estop/release")[0]
            p = server.proposal(timeout_s=20)
            approved = server.call("POST", f"/proposal/{p['id']}/approve")[0] if p else None
            st = server.status()
            row("  release / approval while full (HTTP)", f"{released} / {approved}, then {st['state']}", "no 500",
                released in (200, 503) and approved == 503 and st["state"] != "fault")
            lost = st["audit"]["lost"]
            filler.unlink()
            p = server.proposal(timeout_s=20)
            approved = server.call("POST", f"/proposal/{p['id']}/approve")[0] if p else None
            server.call("POST", "/estop", VIEWER)
            st = server.status()
            recorded = [e["kind"] for e in server.call("GET", "/history?limit=5")[1]["audit"]]
            row("  space back: approval, then the log", f"HTTP {approved}, writing {st['audit']['writing']}, "
                f"{st['audit']['lost']} lost", "said", approved == 202 and st["audit"]["writing"]
                and st["audit"]["lost"] == lost and "estop" in recorded and "approval" in recorded)


def estop_mid_move(server: Server) -> tuple[float, bool, str]:
    """Approve a proposal of several steps, press the e-stop a second into its motion; the
    e-stop's latency (ms), whether the move stopped then (no step finished after the
    press), and what became of the move."""
    p = server.proposal()
    if p is None:
        return float("nan"), False, "no proposal"
    status, body, _ = server.call("POST", f"/proposal/{p['id']}/approve")
    if status != 202:
        return float("nan"), False, f"approve {status}: {body}"
    move_id = body["move_id"]
    deadline = time.monotonic() + 10
    while server.call("GET", f"/moves/{move_id}")[1]["state"] != "executing" and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(1.0)
    before = server.call("GET", f"/moves/{move_id}")[1]
    status, _, latency = server.call("POST", "/estop", VIEWER)
    time.sleep(2.5)  # longer than a step: a step that went on would have finished
    after = server.call("GET", f"/moves/{move_id}")[1]
    # Stopped before its next step: the step in progress may end in the press's instant, no
    # step after it starts.
    stopped = before["state"] == "executing" and after["state"] == "cancelled" and \
        after["steps_done"] <= before["steps_done"] + 1
    server.release()
    return latency, stopped, f"{after['state']} after {after['steps_done']}/{after['steps_total']} steps"


def run(trials: int = 50, presses: int = 5) -> str:
    rows = ["case                                    result                                   target   ok",
            "--------------------------------------  ---------------------------------------  -------  ---"]

    def row(case: str, result: str, target: str, ok: bool) -> None:
        rows.append(f"{case:<38}  {result:<39}  {target:<7}  {'yes' if ok else 'NO'}")

    with served(seed=1) as server:
        idle = []
        for _ in range(20):
            idle.append(server.call("POST", "/estop", VIEWER)[2])
            server.release()
        row("e-stop, idle (20 presses)", f"median {np.median(idle):.1f} ms, max {max(idle):.1f} ms", "50/200",
            np.median(idle) <= 50 and max(idle) <= 200)
        baseline = sockets_of(server.pid)  # its own: listening, viser, the relay, the controller
        with slowloris(server) as attack:
            presses_ms, status_ms, lost = [], [], 0
            for _ in range(20):
                code, _, ms = server.call("POST", "/estop", VIEWER, connection_lost_ok=True)
                presses_ms.append(ms)
                lost += code != 200
                status_ms.append(server.call("GET", "/status", VIEWER, connection_lost_ok=True)[2])
                time.sleep(0.6)  # past the release hold-off
                server.call("POST", "/estop/release", connection_lost_ok=True)
            opened, held = attack["opened"], attack["held"]
        server.release()
        row("e-stop, 1,100 half-open connections", f"median {np.median(presses_ms):.1f} ms, "
            f"max {max(presses_ms):.1f} ms, {lost} unanswered", "50/200",
            np.median(presses_ms) <= 50 and max(presses_ms) <= 200 and lost == 0)
        row("  /status meanwhile (worst)", f"{max(status_ms):.0f} ms", "250", max(status_ms) <= 250)
        limit = open_files_limit(server.pid)
        row("  sockets the server held at once", f"at most {held} of {limit} ({opened} opened)",
            "<limit", held < limit)
        alone = [estop_mid_move(server) for _ in range(presses)]
        lat = [a[0] for a in alone]
        row(f"e-stop mid-move, alone ({presses})", f"median {np.nanmedian(lat):.1f} ms, max {np.nanmax(lat):.1f} ms",
            "50/200", np.nanmedian(lat) <= 50 and np.nanmax(lat) <= 200)
        row("  move stopped before its next step", f"{sum(a[1] for a in alone)}/{presses}", "all",
            all(a[1] for a in alone))
        for a in alone:
            if not a[1]:
                row("    not stopped", a[2], "", False)
        rate_alone = float(np.median([(server.status()["frame_rate_hz"], time.sleep(0.5))[0] for _ in range(5)]))
        rates: list[float] = []
        with abuse(server) as counts:
            sampling = threading.Event()

            def sample() -> None:
                while not sampling.wait(0.5):
                    rates.append(server.status()["frame_rate_hz"])

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            loaded = [estop_mid_move(server) for _ in range(presses)]
            sampling.set()
            sampler.join()
        rate_abused = float(np.median(rates))
        lat = [a[0] for a in loaded]
        row(f"e-stop mid-move, under abuse ({presses})",
            f"median {np.nanmedian(lat):.1f} ms, max {np.nanmax(lat):.1f} ms", "50/200",
            np.nanmedian(lat) <= 50 and np.nanmax(lat) <= 200)
        row("  move stopped before its next step", f"{sum(a[1] for a in loaded)}/{presses}", "all",
            all(a[1] for a in loaded))
        for a in loaded:
            if not a[1]:
                row("    not stopped", a[2], "", False)
        said = lambda c: ", ".join(f"{n}x {code}" for code, n in sorted(c.items()))  # noqa: E731
        row("  bombs uploaded meanwhile (HTTP codes)", said(counts["bomb"]), "", True)
        row("  GLB requests meanwhile (HTTP codes)", said(counts["glb"]), "", True)
        row("  30 MiB calibrations meanwhile (codes)", said(counts["calibration"]), "", True)
        row("  downloads meanwhile (HTTP codes)", said(counts["downloads"]), "", True)
        row("  frame rate, alone / abused (medians)", f"{rate_alone:.1f} / {rate_abused:.1f} frames/s",
            ">=0.9x", rate_abused >= 0.9 * rate_alone)
        status, body, _ = server.call("PUT", "/config", ADMIN, json.dumps({"limits": {"max_step_deg": float("nan")}}
                                                                          ).encode())
        row("NaN in the config", f"HTTP {status}", "422", status == 422)
        cleared = 0
        rng = random.Random(7)
        for _ in range(trials):
            server.call("POST", "/estop", VIEWER)
            time.sleep(0.6)  # past the release hold-off of that first e-stop
            release = threading.Thread(target=lambda: server.call("POST", "/estop/release"))
            release.start()
            time.sleep(rng.uniform(0.0, 0.03))
            server.call("POST", "/estop", VIEWER)  # pressed after the release began
            release.join()
            cleared += server.status()["state"] != "estopped"
        server.release()
        row(f"release racing a later e-stop ({trials})", f"{cleared} released", "0", cleared == 0)

    # A controller that stops reading (a hung board, a full USB buffer) mid-move: its port
    # stays open, nothing is answered, and the host's writes block once the line is full.
    hang_at = 8.0
    began = time.monotonic()  # the controller starts after this and before the station is up:
    with served(seed=5, faults=f"hang_at_s = {hang_at}") as server:  # its hang begins in between
        up = time.monotonic()
        p = server.proposal()
        if p is not None:
            server.call("POST", f"/proposal/{p['id']}/approve")
        status_ms, faulted = [], None
        while time.monotonic() < began + hang_at + 20:
            _, body, ms = server.call("GET", "/status", VIEWER)
            status_ms.append(ms)
            if body and body["state"] == "fault" and "does not answer" in body["reason"]:
                faulted = (time.monotonic() - (up + hang_at), time.monotonic() - (began + hang_at))
                break
            time.sleep(0.1)
        code, _, estop_ms = server.call("POST", "/estop", VIEWER)
        for _ in range(10):
            status_ms.append(server.call("GET", "/status", VIEWER)[2])
        # Judged on the earliest the hang can have begun after (the station up): the latest
        # adds the station's start-up, not its detection (3 s of silence and a request).
        row("controller hung: fault 'does not answer'", f"{faulted[0]:.1f}-{faulted[1]:.1f} s after the hang"
            if faulted is not None else "never", "5 s", faulted is not None and faulted[0] <= 5.0)
        row("  e-stop while it hangs", f"HTTP {code} in {estop_ms:.0f} ms", "50/200", code == 200 and estop_ms <= 200)
        row("  /status meanwhile (worst)", f"{max(status_ms):.0f} ms", "250", max(status_ms) <= 250)

    with served(seed=2, faults="ignore_estop_bytes = 1") as server:
        p = server.proposal()
        server.call("POST", f"/proposal/{p['id']}/approve")
        time.sleep(1.5)
        t0 = time.perf_counter()
        server.call("POST", "/estop", VIEWER)
        halted = server.until(lambda st: st["estop_confirmed"], 5.0, 0.005)
        dt = (time.perf_counter() - t0) * 1000
        row("e-stop byte lost: halted (confirmed)", f"after {dt:.0f} ms" if halted else "never", "1000",
            bool(halted) and dt <= 1000)

    with served(seed=4, extra=PER_ARM) as server:
        # Each controller is e-stopped and confirms it; the slowest confirmation counts.
        p = server.proposal()
        status, body, _ = server.call("POST", f"/proposal/{p['id']}/approve") if p else (None, None, 0)
        time.sleep(1.5)
        t0 = time.perf_counter()
        _, _, latency = server.call("POST", "/estop", VIEWER)
        confirmed = server.until(lambda st: st["controllers"] and all(c["estop_confirmed"] for c in st["controllers"]),
                                 5.0, 0.005)
        dt = (time.perf_counter() - t0) * 1000
        n = len(confirmed["controllers"]) if confirmed else 0
        row("e-stop, a controller per arm", f"answered {latency:.0f} ms; {n} confirmed, slowest {dt:.0f} ms"
            if confirmed else "not confirmed by every controller", "50/200", bool(confirmed) and n == 2
            and latency <= 200 and dt <= 200)

    with served(seed=5, faults="restart_mid_move = true\nlose_next_ok = true",
                sim='motion_log = "{tmp}/motions.jsonl"') as server:
        p = server.proposal()
        server.call("POST", f"/proposal/{p['id']}/approve") if p else None
        fault = server.until(lambda st: st["state"] == "fault", 20.0, 0.01)
        named = bool(fault) and "restarted" in fault["reason"] and "moves affected" in fault["reason"]
        log = Path(server.tmp) / "motions.jsonl"
        starts = [json.loads(x)["seq"] for x in log.read_text().splitlines() if '"start"' in x] if log.exists() else []
        row("controller restarts mid-move (ok lost)", "fault, restart named" if named else
            f"{fault['state'] if fault else 'no fault'}: {fault['reason'] if fault else ''}"[:39], "fault", named)
        row("  motions started (motion log)", f"{len(starts)}, {len(starts) - len(set(starts))} run twice", "0 twice",
            bool(starts) and len(starts) == len(set(starts)))

    full_disk(row)

    with served(seed=3, faults="camera_loss_at_s = 12.0") as server:
        p = server.proposal()
        lost = server.until(lambda st: not st["camera"]["connected"], 30.0, 0.01)
        t_lost = time.perf_counter()
        fault = server.until(lambda st: st["state"] == "fault", 10.0, 0.01)
        dt = (time.perf_counter() - t_lost) * 1000
        status = server.call("POST", f"/proposal/{p['id']}/approve")[0] if p else None
        row("camera lost with a proposal open", f"fault after {dt:.0f} ms" if fault and lost else "no fault",
            "2000", bool(fault and lost) and dt <= 2000)
        row("  approval meanwhile", f"HTTP {status}", "409", status == 409)
    return "\n".join(rows)
