"""The demo page in a real browser: Debian's chromium, headless, driven by Playwright, against a live
``modiff serve``. Its bundle is a puppet (``make_analytic_bundle(hold=True)`` with the shipped default
model's normalization: every frame is that model's mean pose, a body, at no compute cost, so the
frame rate does not depend on how busy the machine is), or the bundle ``DEMO_BUNDLE`` names.

One scenario runs once per module (load, stream, hold W, press A, screenshot, straighten, press D,
move a gamepad's stick, click a button, download the take as BVH, close) and each test checks one property of it. Waits are on conditions, bounded; never sleeps.

    DEMO_BUNDLE=default DEMO_SCREENSHOT=docs/demo.png bash scripts/test.sh tests/service/test_demo_browser.py

rewrites ``docs/demo.png`` from the shipped default model.
"""

from __future__ import annotations

import base64
import io
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx
import numpy as np
import pytest

from model.runtime.trajectory import dr_positive_from_words, left_turn_sign
from service_support import bvh_positions, free_port
from tests.fixtures.processes import stop_process

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
LOCAL_HOSTS = {"127.0.0.1", "localhost"}
TURN_FRAMES = 30  # frames the character is steered left (then right)


def _need_chromium() -> None:
    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail("CI must install Debian's chromium (.ci/run)")
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")


def _wait(predicate, what: str, timeout: float = 60.0, page=None) -> None:
    """Poll until ``predicate()``; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        if page is not None:
            page.wait_for_timeout(20)  # lets the page's own loop run
        else:
            time.sleep(0.02)


def _gauge(url: str, name: str) -> float:
    m = re.search(rf"^{name} (\S+)$", httpx.get(url + "/metrics", timeout=5).text, re.M)
    return float(m.group(1)) if m else float("nan")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A real ``modiff serve`` on free loopback ports; yields its base URL."""
    bundle = os.environ.get("DEMO_BUNDLE")
    if not bundle:
        import json

        from model.runtime.bundle import shipped_bundle
        from tests.fixtures.bundles import make_analytic_bundle

        shipped = json.loads((shipped_bundle() / "manifest.json").read_text())
        bundle = str(make_analytic_bundle(tmp_path_factory.mktemp("puppet"), hold=True, default_sampler=("ddim", 1),
                                          normalization=shipped["normalization"]))  # one network call a frame
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODIFF_")}
    env.update(PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]), MODIFF_INTRA_OP_THREADS="1",
               MODIFF_STREAM_CAPACITY="4")  # not the self-benchmark: a busy machine must not refuse the page
    http_port = free_port()
    log = tmp_path_factory.mktemp("serve") / "serve.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "modiff.cli", "serve", "--bundle", bundle, "--host", "127.0.0.1",
             "--port", str(http_port), "--grpc-port", str(free_port())], cwd=REPO, env=env, stdout=out,
            stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{http_port}"
    try:
        def ready() -> bool:
            assert proc.poll() is None, log.read_text()
            try:
                return httpx.get(url + "/readyz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        _wait(ready, "the service to be ready", timeout=120)
        yield url
    finally:
        stop_process(proc, timeout=30)


@pytest.fixture(scope="module")
def scenario(served, tmp_path_factory):
    """Drive the page once and record what the tests check."""
    _need_chromium()
    from playwright.sync_api import sync_playwright

    rec: dict = {"console_errors": [], "page_errors": [], "requests": [], "websockets": []}
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=str(CHROMIUM), headless=True,
            args=FLAGS, viewport={"width": 960, "height": 600}, device_scale_factor=1)
        try:
            page = context.new_page()
            # A gamepad the test can move: the Gamepad API has no synthetic events, so the page's
            # navigator.getGamepads() sees window.fakePad while the test sets one.
            page.add_init_script("""(() => { const real = navigator.getGamepads.bind(navigator);
                navigator.getGamepads = () => (window.fakePad ? [window.fakePad] : real()); })();""")
            page.on("console", lambda m: m.type == "error" and rec["console_errors"].append(m.text))
            page.on("pageerror", lambda e: rec["page_errors"].append(str(e)))
            page.on("request", lambda r: rec["requests"].append(r.url))
            page.on("websocket", lambda ws: rec["websockets"].append(ws.url))
            page.goto(served + "/demo?seed=7&session=browser-test")
            state = lambda expr: page.evaluate(f"() => window.modiffDemo.{expr}")  # noqa: E731

            _wait(lambda: state("frames") >= 45, "45 frames", page=page)
            rec["active_streams_open"] = _gauge(served, "modiff_active_streams")
            page.keyboard.down("KeyW")
            _wait(lambda: state("log.filter(f => f.command === 'walk').length") >= 25, "25 walking frames", page=page)
            for key, command in (("KeyA", "turn-left"), ("KeyD", "turn-right")):
                page.keyboard.down(key)
                _wait(lambda: state(f"log.filter(f => f.command === '{command}').length") >= TURN_FRAMES + 2,
                      f"{command} frames", page=page)
                page.keyboard.up(key)
                if key == "KeyA":  # mid-turn: the figure, and the page as docs/demo.png shows it
                    rec["box"], rec["dpr"] = state("figureBox"), state("dpr")
                    data_url = page.evaluate("() => document.getElementById('view').toDataURL('image/png')")
                    rec["canvas_png"] = base64.b64decode(data_url.split(",", 1)[1])
                    if os.environ.get("DEMO_SCREENSHOT"):
                        page.screenshot(path=str(Path(os.environ["DEMO_SCREENSHOT"]).resolve()))
                n = state("frames")
                _wait(lambda: state("frames") >= n + 25, "25 frames walking straight again", page=page)
            page.keyboard.up("KeyW")
            # the gamepad: left stick right and forward, then released
            page.evaluate("""() => { window.fakePad = { connected: true, axes: [0.8, -1.0, 0, 0],
                buttons: Array.from({ length: 16 }, () => ({ pressed: false, value: 0 })) }; }""")
            _wait(lambda: state("log.filter(f => f.input === 'gamepad').length") >= TURN_FRAMES // 2,
                  "gamepad frames", page=page)
            page.evaluate("() => { window.fakePad = null; }")
            # an on-screen button holds its command until another is clicked
            page.click("#buttons button[data-command='turn-left']")
            _wait(lambda: state("log.filter(f => f.input === 'buttons' && f.command === 'turn-left').length")
                  >= TURN_FRAMES // 2, "button frames", page=page)
            page.click("#buttons button[data-command='stop']")
            # "download BVH": the take so far, converted by POST /bvh, saved by the browser
            with page.expect_download(timeout=60000) as download:
                page.click("#download")
            rec["bvh_name"] = download.value.suggested_filename
            rec["bvh_text"] = Path(download.value.path()).read_text()
            _wait(lambda: state("download") is not None and state("download") != "saving", "the download note", page=page)
            rec["download_note"], rec["take"] = state("download"), state("take")
            rec["log"] = state("log")
            rec["key_log"] = state("keyLog")
            rec["panel"] = {k: page.inner_text(f"#{k}") for k in ("fps", "latency", "model", "sampler", "heading")}
            rec["heading_now"] = page.evaluate("""() => ({  // in one turn of the page's loop: consistent
                attr: Number(document.getElementById('view').dataset.heading), state: window.modiffDemo.heading,
                logged: window.modiffDemo.log.at(-1).heading, panel: document.getElementById('heading').textContent })""")
            rec["model_info"] = httpx.get(served + "/model", timeout=5).json()
            page.close()
            rec["active_streams_closed"] = _gauge(served, "modiff_active_streams")
            _wait(lambda: _gauge(served, "modiff_active_streams") == 0, "the stream to be freed", timeout=20)
            rec["active_streams_after"] = _gauge(served, "modiff_active_streams")
        finally:
            context.close()
    return rec


def test_the_page_loads_with_no_error_and_no_request_leaving_the_machine(scenario):
    assert scenario["console_errors"] == [] and scenario["page_errors"] == []
    hosts = {urlparse(u).hostname for u in scenario["requests"] + scenario["websockets"]}
    assert hosts <= LOCAL_HOSTS, hosts
    paths = {urlparse(u).path for u in scenario["requests"]}
    assert {"/demo", "/demo/demo.js", "/demo/demo.css", "/model"} <= paths, paths
    assert [urlparse(u).path for u in scenario["websockets"]] == ["/v1/stream"]


def test_it_streams_at_least_40_frames_at_about_20_per_second(scenario):
    log = scenario["log"]
    assert [f["index"] for f in log[:45]] == list(range(45))  # every frame, in order
    t = np.array([f["t"] for f in log[5:45]]) / 1000.0  # arrival times (s) after the first few
    fps = (len(t) - 1) / (t[-1] - t[0])
    assert 14.0 < fps < 26.0, fps  # the page asks for one frame per 1/20 s; the server keeps up
    panel = scenario["panel"]
    assert scenario["model_info"]["name"] in panel["model"] and "steps" in panel["sampler"]
    assert re.fullmatch(r"\d+(\.\d)?", panel["fps"]) and re.fullmatch(r"\d+ / \d+ ms", panel["latency"])


@pytest.mark.parametrize("key,command,direction", [("KeyA", "turn-left", 1.0), ("KeyD", "turn-right", -1.0)])
def test_a_key_press_turns_the_character_the_commanded_way(scenario, key, command, direction):
    """The first control sent after the key goes down carries its command (no frame in between),
    and the reported heading moves the commanded way from the next frame on (docs/API.md: the
    delay is at most two frame periods plus the control-to-frame latency)."""
    left = left_turn_sign(dr_positive_from_words(scenario["model_info"]["control_sign"]))  # +1: dr > 0 turns left
    press = next(k for k in scenario["key_log"] if k["code"] == key)
    log = {f["index"]: f for f in scenario["log"]}
    k = min(i for i, f in log.items() if f["command"] == command)
    assert k == press["nextFrame"], (k, press)
    assert log[k - 1]["command"] == "walk"
    heading = np.array([log[i]["heading"] for i in range(k - 5, k + TURN_FRAMES + 1)])
    steps = np.diff(heading)  # step j moves frame k - 5 + j to the next
    np.testing.assert_allclose(steps[:5], 0.0, atol=1e-6)  # walking straight before the key
    assert np.all(direction * left * steps[5:] > 0), steps  # from frame k to k + 1 on: the commanded way
    assert np.all(direction * left * np.diff(steps[5:]) > -1e-6)  # the turn ramps up (float32 roots)
    assert direction * left * (steps[5] - steps[-1]) < 0 and abs(steps[5]) < abs(steps[-1]) / 3  # not stepped
    assert direction * left * (heading[-1] - heading[5]) > 0.01


def test_the_gamepad_and_the_buttons_steer_too(scenario):
    left = left_turn_sign(dr_positive_from_words(scenario["model_info"]["control_sign"]))
    log = scenario["log"]
    pad = [f for f in log if f["input"] == "gamepad"]
    assert pad and {f["command"] for f in pad} == {"turn-right"}  # stick to the right, forward
    i = log.index(pad[0])
    steps = np.diff([f["heading"] for f in log[i:i + len(pad) + 1]])
    assert np.all(-left * steps[1:] > 0), steps  # turning right from the frame after the first
    held = [f for f in log if f["input"] == "buttons" and f["command"] == "turn-left"]
    j = log.index(held[0])
    rate = np.diff([f["heading"] for f in log[j:j + len(held) + 1]])
    assert np.all(left * np.diff(rate) > -1e-6), rate  # the yaw rate swings towards left, ramped
    assert left * (rate[-1] - rate[0]) > 0.01


def test_the_page_reports_the_heading_for_tests_and_people(scenario):
    now = scenario["heading_now"]
    assert now["attr"] == pytest.approx(now["state"], abs=1e-5) and now["state"] == now["logged"]
    assert float(now["panel"].split("°")[0]) == pytest.approx(np.degrees(now["state"]), abs=0.1)
    assert max(abs(f["heading"]) for f in scenario["log"]) > 0.05  # it turned: a heading stuck at 0 fails


def test_the_screenshot_shows_the_figure(scenario):
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(scenario["canvas_png"])).convert("RGB")).astype(int)  # (H, W, 3)
    box, dpr = scenario["box"], scenario["dpr"]
    x0, y0 = int(box["x0"] * dpr), int(box["y0"] * dpr)
    x1, y1 = int(np.ceil(box["x1"] * dpr)), int(np.ceil(box["y1"] * dpr))
    assert 0 <= x0 < x1 <= img.shape[1] and 0 <= y0 < y1 <= img.shape[0] and y1 - y0 > 40, box
    assert tuple(img[2, img.shape[1] - 3]) == (0x10, 0x15, 0x1C)  # a corner: the background colour
    bright = img.max(axis=2) >= 180  # bones and joints; the background, grid and path are darker
    inside = bright[y0:y1 + 1, x0:x1 + 1].sum()
    assert inside >= 200, inside
    assert inside >= 0.8 * bright.sum()  # what is bright is the figure


def test_closing_the_page_frees_the_stream(scenario):
    assert scenario["active_streams_open"] == 1
    assert scenario["active_streams_after"] == 0


def test_the_take_downloads_as_bvh_that_bvhio_reads_back(scenario, tmp_path):
    """The BVH the page saved holds the frames it had received when clicked, on their root path:
    bvhio's forward kinematics gives the joints the stream sent within 1 cm."""
    from model.runtime.trajectory import to_world

    text, take, names = scenario["bvh_text"], scenario["take"], scenario["model_info"]["skeleton"]["joints"]
    assert scenario["bvh_name"] == "browser-test.bvh"
    n = int(re.search(r"^Frames: (\d+)$", text, re.M).group(1))
    assert scenario["download_note"] == f"saved {n} frames" and 45 < n <= len(take["frames"])
    got, frame_time = bvh_positions(text, names, tmp_path)
    assert frame_time == pytest.approx(1.0 / scenario["model_info"]["fps"])
    sent = to_world(np.asarray(take["frames"][:n], np.float32), np.asarray(take["trajectory"][:n], np.float32))
    sent = sent.reshape(n, len(names), 3)
    # The puppet's bones are rigid: within 1 cm. A real model's generated bones stretch a little
    # (DEMO_BUNDLE): the file's fixed offsets then differ from the stream's joints by up to about
    # the take's largest bone-length deviation, along a chain of two bones.
    parents = scenario["model_info"]["skeleton"]["parents"]
    bones = np.stack([np.linalg.norm(sent[:, j] - sent[:, p], axis=-1) for j, p in enumerate(parents) if p >= 0], 1)
    deviation = np.abs(bones - bones.mean(0)).max()
    assert np.linalg.norm(got - sent, axis=-1).max() <= 0.01 + 2 * deviation, deviation
    heading = np.asarray(take["trajectory"][:n])[:, 2]
    assert np.ptp(heading) > 0.05  # the take holds the turns, not only the start
