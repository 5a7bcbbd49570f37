"""The served station's bench: capture-to-client latency and frame rate with viewers on
the stream (``viewer_clients`` is also the safety bench's crowd)."""

from __future__ import annotations

import time

import numpy as np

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


CAMERA_HZ = 30.0  # the camera the pipeline must keep up with while serving (issue 29)


def _spawn_serve(port: int, config: str | None = None):
    """``trussalign serve`` on ``port`` (with a config file), started: its process."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, TRUSSALIGN_OPERATOR_TOKEN="bench-operator-token")
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port),
                             *(("--config", config) if config else ())], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    said = []
    for line in proc.stdout:
        said.append(line)
        if "API documentation" in line:
            return proc
    proc.wait(timeout=15)
    raise RuntimeError(f"trussalign serve did not start (exit {proc.returncode}):\n{''.join(said[-20:])}")


def camera_rate(seconds: float = 8.0) -> tuple[float, float]:
    """The station serving an operator from a ``CAMERA_HZ`` camera: frames measured per
    second (the station's own ``frame_rate_hz``, median of its readings) and frames the
    operator's stream received per second. The camera replays rendered station frames
    (uncompressed, so that reading them costs what a camera driver's buffer does: the
    simulated camera's rendering, 50 ms a frame, would be the limit, not the pipeline)."""
    import asyncio
    import json
    import tempfile
    import urllib.request
    from pathlib import Path

    import cv2
    import websockets

    from app.serve import free_port
    from vision.render import render
    from vision.rigs import misaligned_beam, station_rig

    rig = station_rig()
    rng = np.random.default_rng(30)
    with tempfile.TemporaryDirectory() as folder:
        for k in range(4):
            beams = tuple(misaligned_beam(rig, label, rng, max_tilt_deg=5.0, max_shift_mm=15.0) for label in rig.nominal)
            cv2.imwrite(str(Path(folder) / f"frame{k}.bmp"), render(rig.scene(beams), rng))
        config = Path(folder) / "station.toml"
        config.write_text(f'data_dir = "{folder}/data"\n[camera]\nsource = "replay:{folder}"\n'
                          f"rate_hz = {CAMERA_HZ}\nbackground_subtraction = false\n")
        port = free_port(with_next=True)
        proc = _spawn_serve(port, str(config))
        try:
            url = f"ws://127.0.0.1:{port}/api/v1/stream?token=bench-operator-token"
            status = urllib.request.Request(f"http://127.0.0.1:{port}/api/v1/status",
                                            headers={"Authorization": "Bearer bench-operator-token"})

            async def run() -> tuple[float, float]:
                rates, got = [], []
                # serve says where its page is as uvicorn starts: the port may open a moment later.
                for _ in range(60):
                    try:
                        ws = await websockets.connect(url, max_size=None)
                        break
                    except OSError:
                        await asyncio.sleep(0.5)
                else:
                    raise RuntimeError(f"the station's stream at port {port} did not open in 30 s")
                async with ws:
                    await asyncio.sleep(2.0)
                    stop = time.time() + seconds
                    next_poll = time.time()
                    while time.time() < stop:
                        await ws.recv()
                        await ws.recv()
                        got.append(time.time())
                        await ws.send("ack")
                        if time.time() >= next_poll:
                            next_poll += 0.5
                            body = await asyncio.to_thread(lambda: urllib.request.urlopen(status, timeout=5).read())
                            rates.append(json.loads(body)["frame_rate_hz"])
                return float(np.median(rates)), (len(got) - 1) / (got[-1] - got[0])

            return asyncio.run(run())
        finally:
            proc.terminate()
            proc.wait(timeout=15)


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

    port = free_port(with_next=True)  # serve puts viser on the next
    proc = _spawn_serve(port)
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
                "import asyncio, sys, time; from app.bench.serve import viewer_clients; "
                f"asyncio.run(viewer_clients({url!r}, {n_viewers}, time.time() + {seconds + 4.0}))")])
        await asyncio.sleep(2.0)
        stop = time.time() + seconds
        operator: list = []
        await client(stop, operator)
        if crowd is not None:
            crowd.wait(timeout=30)
        fps = (len(operator) - 1) / (operator[-1][0] - operator[0][0])
        return fps, float(np.median([l for _, l in operator])), float(np.percentile([l for _, l in operator], 95))

    def browser(scene: bool) -> tuple[str, float, str]:
        """The page in Debian's Chromium, sampled for ``seconds``: its own latency readout,
        the median of the frames/s it shows, and (3-D view open) the pace it set the view
        to, once settled (the page slows the view in steps, 4 s apart)."""
        chromium = "/usr/bin/chromium"
        if not os.path.exists(chromium):
            return "n/a (no /usr/bin/chromium)", float("nan"), ""
        from playwright.sync_api import sync_playwright

        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=chromium, args=[
                "--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync"])
            page = b.new_page(viewport={"width": 1500, "height": 1000})
            page.goto(f"http://127.0.0.1:{port}/?token=bench-operator-token" + ("&scene=1" if scene else ""))
            page.wait_for_timeout(20000 if scene else 3000)
            latency, shown = [], []
            stop = time.time() + seconds
            while time.time() < stop:
                page.wait_for_timeout(200)
                latency.append(float(page.text_content("[data-testid=latency]")))
                shown.append(float(page.text_content("[data-testid=display-rate]")))
            pace = page.text_content("[data-testid=scene-pace]") if scene else ""
            b.close()
        return f"{np.median(latency):.0f} ms median, {max(latency):.0f} ms max", float(np.median(shown)), pace

    try:
        alone = asyncio.run(run(0))
        crowd = asyncio.run(run(viewers))
        page_plain = browser(False)
        page_scene = browser(True)
    finally:
        proc.terminate()
        proc.wait(timeout=15)
    measured, streamed = camera_rate(seconds)
    lines = ["clients            operator frames/s   capture-to-client ms (median, p95)",
             "-----------------  -----------------  ------------------------------------",
             f"operator alone     {alone[0]:>17.1f}  {alone[1]:>18.1f} {alone[2]:>8.1f}",
             f"+ {viewers} viewers       {crowd[0]:>17.1f}  {crowd[1]:>18.1f} {crowd[2]:>8.1f}",
             "",
             f"capture to image shown, the page's own readout in Chromium: {page_plain[0]} (the page as it opens), "
             f"{page_scene[0]} with the 3-D scene shown (software WebGL here)",
             "",
             "the page in Chromium      live image shown, frames/s (median)  target  met",
             "------------------------  -----------------------------------  ------  ---",
             f"3-D view closed           {page_plain[1]:>35.1f}",
             f"3-D view open             {page_scene[1]:>35.1f}  >=0.9x  {'yes' if page_scene[1] >= 0.9 * page_plain[1] else 'NO'}",
             f"  {page_scene[2] or 'the 3-D view did not open'}",
             "",
             f"a {CAMERA_HZ:g} Hz camera (rendered station frames replayed), the operator on the stream:",
             "frames measured/s (station, median)  received/s (operator)  target        met",
             "-----------------------------------  ---------------------  ------------  ---",
             f"{measured:>35.1f}  {streamed:>21.1f}  >= {0.95 * CAMERA_HZ:.1f}/s   "
             f"{'yes' if measured >= 0.95 * CAMERA_HZ else 'NO'}"]
    return "\n".join(lines)
