"""The operator page in a real browser: Debian's Chromium driven by Playwright for Python.

The test installs Chromium with apt-get when /usr/bin/chromium is missing (Playwright's own
browser download is not used)."""

import json
import os
import re
from contextlib import contextmanager
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from app.serve import free_port
from tests.apt import apt_install

CHROMIUM = "/usr/bin/chromium"

pytestmark = pytest.mark.slow  # a real browser


def _ensure_chromium() -> None:
    if not Path(CHROMIUM).exists():
        apt_install(("chromium",), f"the browser tests ({CHROMIUM})")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    _ensure_chromium()
    d = tmp_path_factory.mktemp("serve")
    (d / "station.toml").write_text(
        f'data_dir = "{d / "data"}"\n[sim]\nseed = 2\nspeed_mm_s = 60.0\nspeed_deg_s = 15.0\n[loop]\nstable_frames = 4\n'
        # A busy machine may hold the simulated camera's frames up past 1.5 s: these tests
        # are about the page, not the frame watchdog (tests/app/test_safety.py has that).
        'max_frame_age_s = 10.0\n'
        # 3 frames/s, not 15: the page's tests need frames, not many, and the station takes
        # less of the cores from the tests running beside them (the module alone, with its
        # browser and server: 74 s of CPU at 6 frames/s, 52 s at 3, and 10 s quicker).
        '[camera]\nrate_hz = 3.0\n')
    port = free_port(with_next=True)  # serve puts viser on the next
    env = dict(os.environ, TRUSSALIGN_OPERATOR_TOKEN="operator-token-0001", TRUSSALIGN_VIEWER_TOKEN="viewer-token-00001",
               TRUSSALIGN_ADMIN_TOKEN="admin-token-000001")
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--config", str(d / "station.toml"),
                             "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "API documentation" in line:
            break
    else:
        pytest.fail("server did not start:\n" + "".join(lines))
    yield f"http://127.0.0.1:{port}", lines
    proc.terminate()
    out, _ = proc.communicate(timeout=15)
    assert "trussalign: stopped" in out


@pytest.fixture
def page(server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync"])
        pg = browser.new_page(viewport={"width": 1500, "height": 1000})
        yield pg
        browser.close()


def _frame_number(page) -> int:
    text = page.text_content("[data-testid=frame-id]") or ""
    return int(text.split()[-1]) if text.split() and text.split()[-1].isdigit() else -1


def _approve_label_matches_the_proposal(page, url):
    """The Approve button names each arm's whole move and its time, as the proposal has them."""
    import math

    req = urllib.request.Request(f"{url}/api/v1/proposal", headers={"Authorization": "Bearer operator-token-0001"})
    p = json.loads(urllib.request.urlopen(req).read())
    label = page.text_content("[data-testid=approve]")
    for arm in sorted({s["cylinder"] for s in p["steps"]}):
        deg = sum(abs(s["angle_deg"]) for s in p["steps"] if s["cylinder"] == arm and s["kind"] == "rotate")
        v = [sum(s["vector_mm"][i] for s in p["steps"] if s["cylinder"] == arm and s["kind"] == "translate")
             for i in range(3)]
        if deg:
            assert f"rotate {deg:.2f} deg" in label, (label, p["steps"])
        if math.hypot(*v):
            assert f"move {math.hypot(*v):.1f} mm" in label, (label, p["steps"])
    seconds = max(1, math.floor(p["duration_s"] + 0.5))  # JavaScript's Math.round
    assert label.startswith("Approve ") and f"about {seconds} s" in label
    assert p["duration_s"] > 0 and "workspace" in p["checked"]


def _directions_are_shown_as_angles(page, url):
    """Each beam's direction as yaw and pitch in the camera frame, computed here from the
    measured unit vector (independently of the page), within what two frames differ by."""
    import math
    import re

    req = urllib.request.Request(f"{url}/api/v1/measurement", headers={"Authorization": "Bearer viewer-token-00001"})
    beams = {c["label"]: c for c in json.loads(urllib.request.urlopen(req, timeout=5).read())["cylinders"]}
    rows = page.locator("#beams tr")
    for k in range(rows.count()):
        text = rows.nth(k).text_content()
        label = text[0]
        x, y, z = beams[label]["direction"]
        if x < 0:
            x, y, z = -x, -y, -z
        yaw, pitch = (float(v) for v in re.search(r"yaw ([-+0-9.]+)°, pitch ([-+0-9.]+)°", text).groups())
        assert abs(yaw - math.degrees(math.atan2(z, x))) < 0.05 and abs(pitch - math.degrees(math.atan2(-y, math.hypot(x, z)))) < 0.05


_CONTRAST = """() => {
  // WCAG's contrast ratio of each visible, enabled button's text on its background.
  const lum = (c) => {
    const [r, g, b] = c.match(/[0-9.]+/g).slice(0, 3).map((v) => {
      v = Number(v) / 255;
      return v <= 0.04045 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4;
    });
    return 0.2126 * r + 0.7152 * g + 0.0722 * b;
  };
  return [...document.querySelectorAll("button")].filter((b) => b.offsetParent && !b.disabled).map((b) => {
    const s = getComputedStyle(b);
    const [hi, lo] = [lum(s.color), lum(s.backgroundColor)].sort((x, y) => y - x);
    return [b.id, (hi + 0.05) / (lo + 0.05)];
  });
}"""


def test_operator_workflow(server, page, tmp_path):
    url, lines = server
    assert not any("generated" in l for l in lines)  # tokens were set, none generated
    page.goto(f"{url}/?token=operator-token-0001")
    page.wait_for_function("document.querySelector('[data-testid=frame-id]').textContent.startsWith('frame')")
    first = _frame_number(page)
    page.wait_for_function(f"Number(document.querySelector('[data-testid=frame-id]').textContent.split(' ')[1]) > {first + 2}")
    assert page.get_attribute("[data-testid=frame]", "src").startswith("blob:")

    page.wait_for_function("!document.querySelector('[data-testid=approve]').disabled", timeout=30000)
    # Reject asks why and whether to make a smaller step; the next proposal says it is half.
    page.click("[data-testid=reject]")
    page.fill("[data-testid=reject-reason]", "check the clamp first")
    page.select_option("[data-testid=reject-fraction]", "0.5")
    page.click("[data-testid=reject-confirm]")
    page.wait_for_function("document.querySelector('[data-testid=proposal]').textContent.includes('50 % of the whole move')",
                           timeout=30000)
    assert not page.is_visible("[data-testid=reject-form]")
    req = urllib.request.Request(f"{url}/api/v1/history", headers={"Authorization": "Bearer viewer-token-00001"})
    audit = json.loads(urllib.request.urlopen(req).read())["audit"]
    assert any(e["kind"] == "rejection" and e["detail"]["reason"] == "check the clamp first" for e in audit)
    page.click("[data-testid=reject]")  # and back to the whole move
    page.click("[data-testid=reject-confirm]")
    page.wait_for_function("!document.querySelector('[data-testid=approve]').disabled && "
                           "!document.querySelector('[data-testid=proposal]').textContent.includes('% of the whole move')",
                           timeout=30000)
    _approve_label_matches_the_proposal(page, url)
    assert "waits for your approval" in page.text_content("[data-testid=banner]")
    ratios = page.evaluate(_CONTRAST)
    assert {"approve", "estop", "reject"} <= {b for b, _ in ratios}
    assert all(r >= 4.5 for _, r in ratios), ratios  # WCAG AA for text
    before = float(page.text_content("[data-testid=angle]"))
    decided = page.text_content("[data-testid=decided]")  # the loop's own numbers, not one frame's
    assert "averaged" in decided and "tolerance 0.050 deg, 0.10 mm" in decided
    text = page.text_content("[data-testid=proposal]")
    assert "rotate L" in text and text.count("the pivot") == 1  # "about G" said once
    assert re.search(r"mm toward the held beam's axis[^:\n]*: [0-9.]+ mm (left|right|up|down|toward the camera|away)", text)
    assert "within the limits" in text and "workspace [" in page.text_content("[data-testid=limits]")
    _directions_are_shown_as_angles(page, url)
    # What the headline numbers say through the move, frame by frame.
    page.evaluate("""() => { window.seen = []; const q = (id) => document.querySelector(`[data-testid=${id}]`);
        new MutationObserver(() => window.seen.push([q("angle").textContent, q("decided").textContent,
            q("state").textContent])).observe(q("decided"), {childList: true, characterData: true, subtree: true}); }""")
    before_text = page.text_content("[data-testid=angle]")
    shown_id = page.text_content("[data-testid=proposal]").split()[1]  # "proposal <id>" heads the proposal
    page.click("[data-testid=approve]")
    page.wait_for_selector("[data-testid=progress]", state="visible", timeout=15000)  # executing: progress, ETA
    assert "s left" in page.text_content("[data-testid=eta]")
    page.wait_for_function("document.querySelector('[data-testid=move]').textContent.includes(': done')", timeout=60000)
    assert page.text_content("[data-testid=move]").startswith(f"proposal {shown_id}'s move")  # one id for it
    assert not page.is_visible("[data-testid=progress]")
    page.wait_for_function("document.querySelector('[data-testid=move]').textContent.includes('measured')", timeout=60000)
    page.wait_for_selector("[data-testid=toast]:has-text('done')", timeout=5000)  # said where the eye is
    page.wait_for_function(f"Number(document.querySelector('[data-testid=angle]').textContent) < {before / 5}", timeout=30000)
    # The numbers followed the beams while they moved, said to be one frame's, not averaged.
    moving = [(a, d) for a, d, state in page.evaluate("window.seen") if state in ("executing", "verifying")]
    assert moving and all("live" in d or "no live value" in d for _, d in moving), moving[:3]
    assert any(a != before_text for a, _ in moving), (before_text, moving[:5])
    latency = float(page.text_content("[data-testid=latency]"))
    assert latency > 0  # capture precedes display: zero or less is a clock or stamping error
    page.screenshot(path=str(tmp_path / "page.png"), full_page=True)

    assert not page.is_visible("#viser")  # the 3-D scene opens on request (last: it takes the browser's time)

    page.click("[data-testid=estop]")
    page.wait_for_function("document.querySelector('[data-testid=state]').textContent === 'estopped'")
    assert page.is_visible("[data-testid=toast]:has-text('E-STOP ENGAGED')")
    assert page.is_visible("[data-testid=release]")
    assert page.text_content("[data-testid=estop]") == "E-STOP ENGAGED"  # it shows when engaged
    page.wait_for_timeout(600)  # no release within half a second of an e-stop
    page.once("dialog", lambda d: d.dismiss())  # the release asks first; declined, nothing happens
    page.click("[data-testid=release]")
    page.wait_for_timeout(300)
    assert page.text_content("[data-testid=state]") == "estopped"
    page.once("dialog", lambda d: d.accept())
    page.click("[data-testid=release]")
    page.wait_for_function("document.querySelector('[data-testid=state]').textContent !== 'estopped'")
    # Auto mode and the 1988 method ask first; declined, the station is as it was.
    messages = []
    page.once("dialog", lambda d: (messages.append(d.message), d.dismiss()))
    page.click("[data-testid=auto]")
    page.once("dialog", lambda d: (messages.append(d.message), d.dismiss()))
    page.select_option("#method", "corners")
    page.wait_for_timeout(300)
    assert "without your approval" in messages[0] and "less accurate" in messages[1]
    assert not page.is_checked("[data-testid=auto]") and page.input_value("#method") == "fit"
    req = urllib.request.Request(f"{url}/api/v1/status", headers={"Authorization": "Bearer operator-token-0001"})
    status = json.loads(urllib.request.urlopen(req).read())
    assert status["auto"] is False and status["method"] == "fit"
    # Downloads carry the token in their header: the frame as a PNG, the audit log as CSV.
    with page.expect_download() as got:
        page.click("[data-testid=dl-frame]")
    assert got.value.suggested_filename == "trussalign-frame.png"
    assert Path(got.value.path()).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with page.expect_download() as got:
        page.click("[data-testid=dl-audit]")
    audit_csv = Path(got.value.path()).read_text()
    assert audit_csv.startswith("time,id,ts,kind,") and re.match(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}\+00:00,", audit_csv.splitlines()[1])
    page.click("[data-testid=show-scene]")
    page.wait_for_selector("#viser", state="visible")
    src = page.get_attribute("#viser", "src")
    assert src.startswith("/viser/?websocket=") and "api%2Fv1%2Fviser%2Fws" in src  # through the one door
    # With the view id the page paces it by (slowed while the live image falls behind; the
    # serve bench measures what that keeps of the frame rate).
    assert re.search(r"view%3D[0-9a-f]{24}", src) and page.text_content("[data-testid=scene-pace]").startswith("3-D view:")


SIZES = {"1920x1080": (1920, 1080), "1366x768": (1366, 768), "1024x768": (1024, 768), "phone": (390, 844)}


def test_the_console_fits_each_screen(server, page):
    """At each size the e-stop is on screen and nothing scrolls sideways; from 1024 px wide
    the image fits the viewport's height beside the sidebar and Approve is on the first
    screen, below 900 px one column; scrolled down, the banner still shows the state and the
    two numbers. With TRUSSALIGN_SCREENSHOTS=DIR the page is saved at each size
    (docs/screenshots/)."""
    url, _ = server
    page.goto(f"{url}/?token=operator-token-0001")
    page.wait_for_function("!document.querySelector('[data-testid=approve]').disabled", timeout=30000)
    assert "token" not in page.url  # read, then out of the address bar (and the history)
    page.reload()  # the tab keeps it
    page.wait_for_function("!document.querySelector('[data-testid=approve]').disabled", timeout=30000)
    shots = os.environ.get("TRUSSALIGN_SCREENSHOTS")
    for name, (w, h) in SIZES.items():
        page.set_viewport_size({"width": w, "height": h})
        page.wait_for_timeout(400)
        img, aside = page.locator("[data-testid=frame]").bounding_box(), page.locator("aside").bounding_box()
        stop = page.locator("[data-testid=estop]").bounding_box()
        assert 0 <= stop["y"] and stop["y"] + stop["height"] <= h and stop["x"] + stop["width"] <= w, (name, stop)
        assert page.evaluate("document.documentElement.scrollWidth") <= w, name
        if w >= 1024:  # two columns, Approve on the first screen
            assert img["y"] + img["height"] <= h and aside["x"] >= img["x"] + img["width"], (name, img, aside)
            approve = page.locator("[data-testid=approve]").bounding_box()
            assert approve["y"] + approve["height"] <= h, (name, approve)
        else:
            assert aside["y"] >= img["y"] + img["height"] - 1, (name, img, aside)
        # Scrolled to the bottom, the state and the two numbers are still on screen.
        page.evaluate("window.scrollTo(0, document.body.scrollHeight)")
        page.wait_for_timeout(100)
        banner = page.locator("[data-testid=banner]").bounding_box()
        assert 0 <= banner["y"] and banner["y"] + banner["height"] <= h, (name, banner)
        assert re.search(r"\d+\.\d{3} deg · \d+\.\d{2} mm", page.text_content("[data-testid=banner-numbers]"))
        page.evaluate("window.scrollTo(0, 0)")
        if shots:
            Path(shots).mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(Path(shots) / f"console-{name}.png"))
    if shots:  # and the 3-D view (software rendering: slow, so only for the pictures)
        page.set_viewport_size({"width": 1920, "height": 1080})
        page.click("[data-testid=show-scene]")
        page.wait_for_timeout(12000)
        page.locator("#viser").screenshot(path=str(Path(shots) / "scene-3d.png"))


def test_a_late_image_is_said_to_be_late(server, page):
    """The page's clock runs 2 s ahead of the station's: every image looks 2 s old, and the
    page says so (with its own display rate) instead of looking live."""
    url, _ = server
    page.add_init_script("{ const now = Date.now; Date.now = () => now() + 2000; }")
    page.goto(f"{url}/?token=viewer-token-00001")
    page.wait_for_selector("[data-testid=lag]", state="visible", timeout=15000)
    assert "s old" in page.text_content("[data-testid=lag]") and "frames/s" in page.text_content("[data-testid=lag]")
    # The display rate needs two frames shown; the notice comes with the first.
    page.wait_for_function("parseFloat(document.querySelector('[data-testid=display-rate]').textContent) > 0",
                           timeout=15000)
    assert float(page.text_content("[data-testid=display-rate]")) > 0


@pytest.mark.slow
def test_a_calibration_session_at_the_page_s_minimum_counts(server, page):
    # A calibration session at the page's own minimum counts (15 camera views, 3 poses per
    # plane) through to a verdict, the station never in fault meanwhile; then the bar check.
    url, _ = server
    page.goto(f"{url}/calibrate?token=admin-token-000001")
    page.wait_for_selector("[data-testid=cap-L1]")
    page.click("[data-testid=compute]")
    page.wait_for_function("document.querySelector('[data-testid=error]').textContent.includes('needed')")
    heading = page.text_content("h2")
    views = int(re.search(r"capture (\d+) or more views", heading).group(1))
    poses = int(re.search(r"(\d+) or more poses", page.text_content("main")).group(1))
    planes = [b.get_attribute("data-testid")[4:] for b in page.locator("#plane-buttons button").all()]
    assert views == 15 and poses == 3 and planes == ["L1", "L2", "K1", "K2"]

    def capture(button: str, n: int) -> None:
        page.click(f"[data-testid={button}]")
        page.wait_for_function(f"document.querySelectorAll('[data-testid=captures] figure').length === {n}",
                               timeout=30000)
        assert page.text_content("[data-testid=error]") == ""
        assert page.text_content("[data-testid=state]") != "fault" and page.is_hidden("[data-testid=station-reason]")

    n = 0
    for _ in range(views):
        capture("cap-camera", n := n + 1)
    assert "54 corners" in page.text_content("[data-testid=captures]")
    # The coverage map follows the captures: 8 x 6 cells, those the boards' corners reached shaded.
    cells = page.locator("[data-testid=coverage] .cell")
    assert cells.count() == 48 and page.locator("[data-testid=coverage] .cell.empty").count() < 48
    for plane in planes:
        for _ in range(poses):
            capture(f"cap-{plane}", n := n + 1)
    assert "stripe points" in page.text_content("[data-testid=captures]")
    page.click("[data-testid=compute]")
    page.wait_for_selector("[data-testid=verdict]", state="visible", timeout=120000)
    verdict = page.text_content("[data-testid=verdict]")
    good = "GOOD ENOUGH" in verdict and "NOT GOOD ENOUGH" not in verdict
    assert page.get_attribute("[data-testid=verdict]", "class") == f"verdict {'ok' if good else 'bad'}"
    assert f"camera views: {views}" in verdict and all(f"plane {p}: {poses} poses" in verdict for p in planes)
    if not good:  # the checklist says about how many poses the tolerances need
        needed = int(re.search(r"up to about (\d+) for these tolerances", verdict).group(1))
        assert needed > poses
        # Saving a calibration not good enough asks first; dismissed, nothing is saved.
        page.once("dialog", lambda d: d.dismiss())
        page.click("[data-testid=save]")
        page.wait_for_timeout(500)
        assert "saved to" not in page.text_content("[data-testid=result]")
    page.once("dialog", lambda d: d.accept())
    page.click("[data-testid=save]")
    page.wait_for_function("document.querySelector('[data-testid=result]').textContent.includes('saved to')")
    assert page.text_content("[data-testid=state]") != "fault"
    # The gauge check: one pose of the bar across every plane, checked with its radius.
    capture("cap-bar", n := n + 1)
    page.fill("[data-testid=bar-radius]", "25")
    page.click("[data-testid=check]")
    page.wait_for_function("document.querySelector('[data-testid=check-result]').textContent.includes('HEALTHY')",
                           timeout=30000)
    assert "radius L" in page.text_content("[data-testid=check-result]")


def test_the_calibration_page_for_a_lesser_token(server, page):
    url, _ = server
    page.goto(f"{url}/calibrate?token=viewer-token-00001")
    # A lesser token: the page says what it needs, and offers no command but the e-stop.
    page.wait_for_selector("[data-testid=role-note]", state="visible")
    assert "needs an admin token" in page.text_content("[data-testid=role-note]")
    assert page.is_disabled("[data-testid=cap-camera]") and page.is_disabled("[data-testid=compute]")
    # The e-stop is on this page too, for any token, and the page shows the station's state
    # from the stop's own answer (the next test, a viewer's, finds the station stopped).
    page.wait_for_function("!['…', 'no connection', 'estopped'].includes("
                           "document.querySelector('[data-testid=state]').textContent)")
    page.click("[data-testid=estop]")
    page.wait_for_function("document.querySelector('[data-testid=state]').textContent === 'estopped'", timeout=2000)
    assert page.text_content("[data-testid=estop]") == "E-STOP ENGAGED"
    # The stop's reason and its way out are on this page too (a viewer may not take it).
    assert "emergency stop by" in page.text_content("[data-testid=station-reason]")
    assert page.is_visible("[data-testid=clear-fault]") and page.is_disabled("[data-testid=clear-fault]")


def test_a_viewer_sees_its_role_and_no_command_but_the_e_stop(server, page):
    url, _ = server
    page.goto(f"{url}/?token=viewer-token-00001")
    page.wait_for_function("document.querySelector('[data-testid=frame-id]').textContent.startsWith('frame')")
    page.wait_for_function("document.querySelector('[data-testid=role]').textContent.includes('view only')")
    enabled = page.evaluate("[...document.querySelectorAll('button, input, select')]"
                            ".filter((e) => e.offsetParent && !e.disabled).map((e) => e.id)")
    assert set(enabled) == {"estop", "show-scene"}, enabled  # the e-stop, and looking
    assert page.get_attribute("[data-testid=approve]", "title") == "needs an operator's token"
    assert "needs an admin token" in page.text_content("#calibrate-link")
    page.click("[data-testid=estop]")  # any valid token may stop
    page.wait_for_function("document.querySelector('[data-testid=state]').textContent === 'estopped'")
    # The banner across the page says it in words, in the stop's colour.
    box = page.locator("[data-testid=banner]").bounding_box()
    assert box["width"] >= 0.95 * page.viewport_size["width"]
    assert "E-STOP ENGAGED" in page.text_content("[data-testid=banner]")
    assert "estopped" in page.get_attribute("[data-testid=banner]", "class")
    assert page.is_visible("[data-testid=release]") and page.is_disabled("[data-testid=release]")


def test_calibrate_arms_through_the_running_station(server):
    url, _ = server
    out = subprocess.run([sys.executable, "-m", "app.cli", "calibrate", "arms", "--arm", "K", "--url", url,
                          "--token", "operator-token-0001"], capture_output=True, text=True)
    assert out.returncode == 2 and "403" in out.stderr  # an operator is not an admin
    out = subprocess.run([sys.executable, "-m", "app.cli", "calibrate", "arms", "--arm", "K", "--url",
                          "http://127.0.0.1:9", "--token", "x"], capture_output=True, text=True)
    assert out.returncode == 2 and "is trussalign serve running" in out.stderr
    # The viewer test left the station e-stopped: nothing moves, and the reason is given.
    out = subprocess.run([sys.executable, "-m", "app.cli", "calibrate", "arms", "--arm", "K", "--url", url,
                          "--token", "admin-token-000001"], capture_output=True, text=True)
    assert out.returncode == 2 and "409" in out.stderr and "estopped" in out.stderr


@contextmanager
def _served(config, port, env):
    """``trussalign serve`` on ``port``; the process (killed at the end)."""
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--config", str(config), "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        for line in proc.stdout:
            if "API documentation" in line:
                break
        for _ in range(200):  # the line comes just before uvicorn listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        yield proc
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_a_frozen_or_killed_station_is_shown_lost_and_a_refused_token_stops_retrying(tmp_path, page):
    """A station of its own under the page. Stopped (SIGSTOP: alive, answering nothing) on
    an open proposal: the page says the connection is lost within 3 s and disables Approve;
    an approval sent during the freeze with the frame id the page showed is refused (409)
    when the server wakes 5 s later, and the page comes back live. Killed: lost within 2.5 s.
    Restarted with a new token: the page says to open the new URL and stops retrying."""
    import signal

    port = free_port(with_next=True)
    env = dict(os.environ, TRUSSALIGN_OPERATOR_TOKEN="operator-token-0002")
    auth = {"Authorization": "Bearer operator-token-0002", "Content-Type": "application/json"}
    config = tmp_path / "station.toml"
    config.write_text(f'data_dir = "{tmp_path / "data"}"\n[loop]\nstable_frames = 4\nmax_frame_age_s = 20.0\n')
    with _served(config, port, env) as proc:
        page.goto(f"http://127.0.0.1:{port}/?token=operator-token-0002")
        page.wait_for_function("!document.querySelector('[data-testid=approve]').disabled", timeout=30000)
        assert not page.is_visible("[data-testid=connection]")
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/v1/proposal", headers=auth)
        proposal = json.loads(urllib.request.urlopen(req, timeout=10).read())["id"]
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            seen = _frame_number(page)
            page.wait_for_selector("[data-testid=connection]", state="visible", timeout=3000)
            assert "lost" in page.text_content("[data-testid=connection]")
            assert page.get_attribute("[data-testid=connection]", "role") == "alert"
            assert page.is_disabled("[data-testid=approve]") and page.is_enabled("[data-testid=estop]")
            page.evaluate("""([id, frame, headers]) => { window.approval = fetch(`/api/v1/proposal/${id}/approve`,
                {method: "POST", headers, body: JSON.stringify({frame_id: frame})})
                .then(async (r) => [r.status, await r.text()]); }""", [proposal, seen, auth])
            page.wait_for_timeout(5000)
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        status, detail = page.evaluate("window.approval")
        assert status == 409 and "max_view_age_s" in detail and f"frame {seen}" in detail, (status, detail)
        page.wait_for_selector("[data-testid=connection]", state="hidden", timeout=10000)
        assert _frame_number(page) > seen
        proc.kill()
        # The page's own watchdog looks every 250 ms for a frame older than 1 s.
        page.wait_for_selector("[data-testid=connection]", state="visible", timeout=2500)
        alert = page.text_content("[data-testid=connection]")
        assert "lost" in alert and "hardware emergency stop" in alert
        assert page.is_disabled("[data-testid=approve]") and page.is_enabled("[data-testid=estop]")
        assert page.text_content("[data-testid=state]") == "disconnected"
    with _served(config, port, env):  # restarted: the page's old token is no longer valid
        page.goto(f"http://127.0.0.1:{port}/?token=an-old-token-from-before")
        page.wait_for_function("document.querySelector('[data-testid=connection]').textContent.includes('new URL')",
                               timeout=10000)
        assert page.text_content("[data-testid=state]") == "no access"


def test_the_api_page_renders_with_nothing_from_outside(server, page):
    url, _ = server
    outside = []
    page.route("**/*", lambda route: (outside.append(route.request.url), route.abort())
               if not route.request.url.startswith(url) else route.continue_())
    page.goto(f"{url}/docs")
    page.wait_for_selector(".swagger-ui .opblock", timeout=15000)  # the operations are listed
    assert outside == []


def test_the_page_shows_the_effective_rate_and_the_frames_dropped_on_a_real_like_camera(tmp_path, page):
    # The free-running simulated camera with background subtraction: frames exposed across
    # a switch are dropped; the page says how many measured of the camera's, and why.
    port = free_port(with_next=True)
    env = dict(os.environ, TRUSSALIGN_VIEWER_TOKEN="viewer-token-00003")
    config = tmp_path / "station.toml"
    config.write_text(f'data_dir = "{tmp_path / "data"}"\n[sim]\ncamera = "free-running"\n'
                      f'[camera]\nbackground_subtraction = true\n')
    with _served(config, port, env):
        page.goto(f"http://127.0.0.1:{port}/?token=viewer-token-00003")
        page.wait_for_function("document.querySelector('[data-testid=camera-rate]').textContent.includes('dropped')",
                               timeout=30000)
        text = page.text_content("[data-testid=camera-rate]")
        m = re.fullmatch(r"([\d.]+) of 15(?:\.0)? frames/s measured · (\d+) dropped \((.*)\)", text)
        assert m, text
        reasons = dict(re.fullmatch(r"(.+) (\d+)", part).groups() for part in m.group(3).split(", "))
        assert sum(int(n) for n in reasons.values()) == int(m.group(2))
        assert "lighting uncertain" in reasons
        assert float(m.group(1)) < 15.0  # a pair is two frames and a drop: fewer measured than the camera's


def test_a_request_for_another_host_is_refused(server):
    """DNS rebinding: a page whose own name was pointed at this machine sends its name as the
    Host; serve answers only its own (the address it binds and loopback's names)."""
    import http.client
    from urllib.parse import urlsplit

    url, _ = server
    port = urlsplit(url).port
    answers = {}
    for host in ("evil.example", f"127.0.0.1:{port}", f"localhost:{port}"):
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request("GET", "/api/v1/status", headers={"Host": host, "Authorization": "Bearer viewer-token-00001"})
        answers[host.split(":")[0]] = conn.getresponse().status
        conn.close()
    assert answers == {"evil.example": 400, "127.0.0.1": 200, "localhost": 200}
