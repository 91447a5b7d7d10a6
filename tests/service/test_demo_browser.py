"""The demo page in a real browser: Debian's chromium, headless, driven by Playwright, against a live
``modiff serve --bundle default --bundle styles`` (the shipped default model and the styled model,
whatever ``modiff/bundles/styles`` holds: its name, styles and ramp are read from ``GET /v1/models``;
without that bundle the server serves ``default`` alone and the styled checks skip).

One scenario runs once per module and each test checks one property of it. On the default model:
load, stream, hold W, press A, straighten, press D, move a gamepad's stick, click a button, download
the take as BVH. Then the model picker switches to the styled model (the stream ends, a new one
starts on the 21-joint skeleton): hold W, press the number key of a style, turn left (screenshot),
download that take as BVH, close. Waits are on conditions, bounded; never sleeps; what is checked
is counted in frames (the page's per-frame log and the controls it sent), not timed.

    DEMO_SCREENSHOT=docs/demo.png bash scripts/test.sh tests/service/test_demo_browser.py

rewrites ``docs/demo.png``: the page on the styled model, mid-turn, after the style change.
"""

from __future__ import annotations

import base64
import io
import json
import math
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
STYLED_BUNDLE = "styles"  # modiff/bundles/styles: the styled model (copied there when trained)
NON_COMMERCIAL = re.compile(r"(^|[^A-Za-z0-9-])CC-BY-NC", re.I)  # the page's rule for its "non-commercial" note
LICENCES = {"CC-BY-NC-4.0": True, "CC-BY-NC-SA-4.0": True, "CC-BY-NC-ND-3.0": True, "MIT AND CC-BY-NC-4.0": True,
            "(CC-BY-NC-4.0 OR MIT)": True, "MIT": False, "MIT AND Zlib": False, "CC-BY-4.0": False,
            "CC-BY-SA-4.0": False, "NOASSERTION": False, "": False}  # SPDX expression -> non-commercial?


def _need_chromium() -> None:
    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail("CI must install Debian's chromium (.ci/run)")
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")


def _wait(predicate, what: str, timeout: float = 90.0, page=None) -> None:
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
    """A gauge summed over its labels (``modiff_active_streams`` has one series per model)."""
    text = httpx.get(url + "/metrics", timeout=5).text
    values = re.findall(rf"^{name}(?:\{{[^}}]*\}})? (\S+)$", text, re.M)
    return sum(float(v) for v in values) if values else float("nan")


def _styled_bundle_present() -> bool:
    return (REPO / "modiff" / "bundles" / STYLED_BUNDLE / "manifest.json").exists()


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A real ``modiff serve`` of the shipped bundles on free loopback ports; yields its base URL."""
    bundles = ["default"] + ([STYLED_BUNDLE] if _styled_bundle_present() else [])
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODIFF_")}
    env.update(PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]), MODIFF_INTRA_OP_THREADS="1",
               MODIFF_STREAM_CAPACITY="4")  # not the self-benchmark: a busy machine must not refuse the page
    http_port = free_port()
    log = tmp_path_factory.mktemp("serve") / "serve.log"
    args = [a for b in bundles for a in ("--bundle", b)]
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "modiff.cli", "serve", *args, "--host", "127.0.0.1",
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

        _wait(ready, "the service to be ready", timeout=180)
        yield url
    finally:
        stop_process(proc, timeout=30)


def _sockets_sent(rec: dict) -> list[list[dict]]:
    """The JSON messages the page sent, one list per WebSocket it opened."""
    return [[json.loads(p) for p in sent] for sent in rec["ws_sent"]]


def _style_key(styles: list[str], style: str) -> str:
    k = styles.index(style)
    return f"Digit{'1234567890'[k]}"


@pytest.fixture(scope="module")
def scenario(served, tmp_path_factory):
    """Drive the page once and record what the tests check."""
    _need_chromium()
    from playwright.sync_api import sync_playwright

    models = httpx.get(served + "/v1/models", timeout=5).json()["models"]
    default = next(m for m in models if m["default"])
    styled = next((m for m in models if m["styles"]), None)
    rec: dict = {"console_errors": [], "page_errors": [], "requests": [], "websockets": [], "ws_sent": [],
                 "models": models, "default": default, "styled": styled, "model_info": default}

    def on_websocket(ws):
        rec["websockets"].append(ws.url)
        sent: list = []
        rec["ws_sent"].append(sent)
        ws.on("framesent", lambda payload: sent.append(payload if isinstance(payload, str) else payload.decode()))

    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=str(CHROMIUM), headless=True,
            args=FLAGS, viewport={"width": 960, "height": 600}, device_scale_factor=1, accept_downloads=True)
        try:
            page = context.new_page()
            # A gamepad the test can move: the Gamepad API has no synthetic events, so the page's
            # navigator.getGamepads() sees window.fakePad while the test sets one.
            page.add_init_script("""(() => { const real = navigator.getGamepads.bind(navigator);
                navigator.getGamepads = () => (window.fakePad ? [window.fakePad] : real()); })();""")
            page.on("console", lambda m: m.type == "error" and rec["console_errors"].append(m.text))
            page.on("pageerror", lambda e: rec["page_errors"].append(str(e)))
            page.on("request", lambda r: rec["requests"].append(r.url))
            page.on("websocket", on_websocket)
            page.goto(served + "/demo?seed=7&session=browser-test")
            state = lambda expr: page.evaluate(f"() => window.modiffDemo.{expr}")  # noqa: E731
            count = lambda cond: state(f"log.filter(f => {cond}).length")  # noqa: E731

            def figure() -> tuple[dict, float, bytes]:
                """The figure's screen box, the pixel ratio and the canvas as PNG, from the same drawing
                (one turn of the page's loop: no frame is drawn in between)."""
                got = page.evaluate("""() => ({ box: window.modiffDemo.figureBox, dpr: window.modiffDemo.dpr,
                    png: document.getElementById('view').toDataURL('image/png') })""")
                return got["box"], got["dpr"], base64.b64decode(got["png"].split(",", 1)[1])

            def download(into: dict) -> None:
                """Click "download BVH"; the file the browser saved, the page's note and its take."""
                with page.expect_download(timeout=90000) as dl:
                    page.click("#download")
                into["bvh_name"] = dl.value.suggested_filename
                into["bvh_text"] = Path(dl.value.path()).read_text()
                _wait(lambda: state("download") is not None and state("download") != "saving", "the download note",
                      page=page)
                into["download_note"], into["take"] = state("download"), state("take")

            def panel() -> dict:
                out = {k: page.inner_text(f"#{k}") for k in ("fps", "latency", "model", "license", "sampler", "heading",
                                                            "style")}
                out["nc_note"] = page.evaluate("() => { const n = document.getElementById('nc-note');"
                                               " return n.hidden ? null : n.textContent; }")
                out["style_row_hidden"] = page.evaluate("() => document.getElementById('style-row').hidden")
                out["style_buttons"] = page.evaluate("""() => Array.from(document.querySelectorAll('#styles button'),
                    b => ({ style: b.dataset.style, pressed: b.getAttribute('aria-pressed') === 'true' }))""")
                return out

            # ---------------------------------------------------------------- the default model
            _wait(lambda: state("frames") >= 45, "45 frames", page=page)
            rec["picker"] = page.evaluate("""() => { const p = document.getElementById('model-picker');
                return { value: p.value, options: Array.from(p.options, o => o.value), disabled: p.disabled }; }""")
            rec["start_model"] = {"name": state("modelName"), "joints": state("joints"), "bones": state("bones")}
            rec["non_commercial_rule"] = page.evaluate("""(ids) => Object.fromEntries(ids.map(
                id => [id, window.modiffDemo.isNonCommercial(id)]))""", list(LICENCES))
            rec["active_streams_open"] = _gauge(served, "modiff_active_streams")
            page.keyboard.down("KeyW")
            _wait(lambda: count("f.command === 'walk'") >= 25, "25 walking frames", page=page)
            for key, command in (("KeyA", "turn-left"), ("KeyD", "turn-right")):
                page.keyboard.down(key)
                _wait(lambda: count(f"f.command === '{command}'") >= TURN_FRAMES + 2, f"{command} frames", page=page)
                page.keyboard.up(key)
                if key == "KeyA":  # mid-turn: the figure
                    rec["box"], rec["dpr"], rec["canvas_png"] = figure()
                n = state("frames")
                _wait(lambda: state("frames") >= n + 25, "25 frames walking straight again", page=page)
            page.keyboard.up("KeyW")
            # the gamepad: left stick right and forward, then released
            page.evaluate("""() => { window.fakePad = { connected: true, axes: [0.8, -1.0, 0, 0],
                buttons: Array.from({ length: 16 }, () => ({ pressed: false, value: 0 })) }; }""")
            _wait(lambda: count("f.input === 'gamepad'") >= TURN_FRAMES // 2, "gamepad frames", page=page)
            page.evaluate("() => { window.fakePad = null; }")
            # an on-screen button holds its command until another is clicked
            page.click("#buttons button[data-command='turn-left']")
            _wait(lambda: count("f.input === 'buttons' && f.command === 'turn-left'") >= TURN_FRAMES // 2,
                  "button frames", page=page)
            page.click("#buttons button[data-command='stop']")
            # "download BVH": the take so far, converted by POST /bvh, saved by the browser
            download(rec)
            rec["log"] = state("log")
            rec["key_log"] = state("keyLog")
            rec["drops"] = state("drops")
            rec["panel"] = panel()
            rec["heading_now"] = page.evaluate("""() => ({  // in one turn of the page's loop: consistent
                attr: Number(document.getElementById('view').dataset.heading), state: window.modiffDemo.heading,
                logged: window.modiffDemo.log.at(-1).heading, panel: document.getElementById('heading').textContent })""")

            # ---------------------------------------------------------------- the styled model
            if styled is not None:
                s: dict = {}
                rec["styled_run"] = s
                page.select_option("#model-picker", styled["bundle"])
                _wait(lambda: state("modelName") == styled["name"] and state("status") == "streaming"
                      and state("frames") >= 20, "20 frames of the styled model", page=page)
                s["after_switch"] = {"joints": state("joints"), "bones": state("bones"), "streams": state("streams")}
                _wait(lambda: _gauge(served, "modiff_active_streams") == 1, "the first stream to be freed", timeout=30)
                s["active_streams"] = _gauge(served, "modiff_active_streams")
                s["start_style"], s["frames_per_step"] = state("style"), state("framesPerStep")
                page.keyboard.down("KeyW")
                _wait(lambda: count("f.command === 'walk'") >= 20, "20 walking frames (styled)", page=page)
                target = next(x for x in styled["styles"] if x != s["start_style"])
                s["target"], s["key"] = target, _style_key(styled["styles"], target)
                page.keyboard.press(s["key"])
                _wait(lambda: state("styleChanges.length") == 1, "the style change to be sent", page=page)
                change = state("styleChanges[0]")
                ramp = styled["style"]["ramp_frames"]
                settle = change["frame"] + ramp + s["frames_per_step"] + 10
                _wait(lambda: state("frames") >= settle, f"frame {settle}: the ramp and then some", page=page)
                page.keyboard.down("KeyA")  # a turn, for the picture
                _wait(lambda: count("f.command === 'turn-left'") >= 15, "15 turning frames (styled)", page=page)
                s["box"], s["dpr"], s["canvas_png"] = figure()
                if os.environ.get("DEMO_SCREENSHOT"):  # docs/demo.png: the styled model, its style, mid-turn
                    page.screenshot(path=str(Path(os.environ["DEMO_SCREENSHOT"]).resolve()))
                page.keyboard.up("KeyA")
                page.keyboard.up("KeyW")
                page.click("#buttons button[data-command='stop']")
                download(s)
                s["log"], s["key_log"], s["changes"] = state("log"), state("keyLog"), state("styleChanges")
                s["drops"], s["style_now"], s["ramp_now"] = state("drops"), state("style"), state("ramp")
                s["model_name"], s["bundle"] = state("modelName"), state("modelBundle")
                s["license"], s["non_commercial"] = state("license"), state("nonCommercial")
                s["panel"] = panel()
            page.close()
            rec["active_streams_closed"] = _gauge(served, "modiff_active_streams")
            _wait(lambda: _gauge(served, "modiff_active_streams") == 0, "the stream to be freed", timeout=30)
            rec["active_streams_after"] = _gauge(served, "modiff_active_streams")
        finally:
            context.close()
    return rec


@pytest.fixture
def styled_run(scenario):
    if scenario["styled"] is None:
        pytest.skip(f"no styled model served (modiff/bundles/{STYLED_BUNDLE} is not there)")
    return scenario["styled_run"]


def _rate_ok(log: list[dict], fps: float) -> tuple[bool, float]:
    """Frames arrived at the model's rate, generously: the page asks for one per 1/fps s and never
    more (so not above 1.5 fps), and the stream did not stall (not below fps / 4, a busy machine)."""
    t = np.array([f["t"] for f in log]) / 1000.0
    rate = (len(t) - 1) / (t[-1] - t[0])
    return fps / 4 < rate < 1.5 * fps, rate


def test_the_page_loads_with_no_error_and_no_request_leaving_the_machine(scenario):
    assert scenario["console_errors"] == [] and scenario["page_errors"] == []
    hosts = {urlparse(u).hostname for u in scenario["requests"] + scenario["websockets"]}
    assert hosts <= LOCAL_HOSTS, hosts
    paths = {urlparse(u).path for u in scenario["requests"]}
    assert {"/demo", "/demo/demo.js", "/demo/demo.css", "/v1/models", "/bvh"} <= paths, paths
    streams = 1 if scenario["styled"] is None else 2  # one per model: the picker started the second
    assert [urlparse(u).path for u in scenario["websockets"]] == ["/v1/stream"] * streams


def test_it_streams_at_least_40_frames_at_the_models_rate(scenario):
    log = scenario["log"]
    assert [f["index"] for f in log[:45]] == list(range(45))  # every frame, in order
    ok, rate = _rate_ok(log[5:45], scenario["default"]["fps"])
    assert ok, rate
    panel = scenario["panel"]
    assert scenario["default"]["name"] in panel["model"] and "steps" in panel["sampler"]
    assert re.fullmatch(r"\d+(\.\d)?", panel["fps"]) and re.fullmatch(r"\d+ / \d+ ms", panel["latency"])


def test_the_model_picker_lists_the_served_models_with_the_default_selected(scenario):
    picker, default = scenario["picker"], scenario["default"]
    assert picker["options"] == [m["bundle"] for m in scenario["models"]]
    assert picker["value"] == default["bundle"] and picker["disabled"] == (len(scenario["models"]) < 2)
    start = _sockets_sent(scenario)[0][0]["start"]
    assert start["model"] == default["bundle"] and start["seed"] == 7
    skeleton = default["skeleton"]
    assert scenario["start_model"] == {"name": default["name"], "joints": len(skeleton["joints"]),
                                       "bones": sum(p >= 0 for p in skeleton["parents"])}
    panel = scenario["panel"]
    assert panel["license"] == default["license"]  # next to the name: "MIT AND Zlib" for the shipped default
    assert panel["nc_note"] is None and panel["style_row_hidden"] and "no styles" in panel["style"]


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


@pytest.mark.parametrize("which", ["default", "styled"])
def test_the_screenshot_shows_the_figure(scenario, which):
    from PIL import Image

    if which == "styled":
        if scenario["styled"] is None:
            pytest.skip("no styled model served")
        rec = scenario["styled_run"]
    else:
        rec = scenario
    img = np.asarray(Image.open(io.BytesIO(rec["canvas_png"])).convert("RGB")).astype(int)  # (H, W, 3)
    box, dpr = rec["box"], rec["dpr"]
    x0, y0 = int(box["x0"] * dpr), int(box["y0"] * dpr)
    x1, y1 = int(np.ceil(box["x1"] * dpr)), int(np.ceil(box["y1"] * dpr))
    assert 0 <= x0 < x1 <= img.shape[1] and 0 <= y0 < y1 <= img.shape[0] and y1 - y0 > 40, box
    assert tuple(img[2, img.shape[1] - 3]) == (0x10, 0x15, 0x1C)  # a corner: the background colour
    bright = img.max(axis=2) >= 180  # bones and joints; the background, grid and path are darker
    inside = bright[y0:y1 + 1, x0:x1 + 1].sum()
    assert inside >= 200, inside
    assert inside >= 0.8 * bright.sum()  # what is bright is the figure
    assert y1 - y0 > 1.5 * (x1 - x0)  # upright: a body, taller than wide (seen from behind)


def test_closing_the_page_frees_the_stream(scenario):
    assert scenario["active_streams_open"] == 1
    if scenario["styled"] is not None:
        assert scenario["styled_run"]["active_streams"] == 1  # switching model ended the first stream
    assert scenario["active_streams_after"] == 0


def _check_take_bvh(rec: dict, model: dict, tmp_path) -> None:
    """The BVH the page saved holds the frames it had received when clicked, on their root path, on
    the model's skeleton: bvhio's forward kinematics gives the joints the stream sent."""
    from model.runtime.trajectory import to_world

    text, take, names = rec["bvh_text"], rec["take"], model["skeleton"]["joints"]
    assert rec["bvh_name"] == "browser-test.bvh"
    hierarchy = text.split("MOTION", 1)[0]
    assert sorted(re.findall(r"^\s*(?:ROOT|JOINT) (\S+)", hierarchy, re.M)) == sorted(names)  # every joint, once
    n = int(re.search(r"^Frames: (\d+)$", text, re.M).group(1))
    assert rec["download_note"] == f"saved {n} frames" and 45 < n <= len(take["frames"])
    assert {len(p) for p in take["frames"]} == {3 * len(names)}
    got, frame_time = bvh_positions(text, names, tmp_path)
    assert got.shape == (n, len(names), 3)
    assert frame_time == pytest.approx(1.0 / model["fps"])
    sent = to_world(np.asarray(take["frames"][:n], np.float32), np.asarray(take["trajectory"][:n], np.float32))
    sent = sent.reshape(n, len(names), 3)
    # A generated pose's bones stretch a little: the file's fixed offsets then differ from the
    # stream's joints by up to about the take's largest bone-length deviation, along a chain of two.
    parents = model["skeleton"]["parents"]
    bones = np.stack([np.linalg.norm(sent[:, j] - sent[:, p], axis=-1) for j, p in enumerate(parents) if p >= 0], 1)
    deviation = np.abs(bones - bones.mean(0)).max()
    assert np.linalg.norm(got - sent, axis=-1).max() <= 0.01 + 2 * deviation, deviation


def test_the_take_downloads_as_bvh_that_bvhio_reads_back(scenario, tmp_path):
    _check_take_bvh(scenario, scenario["default"], tmp_path)
    heading = np.asarray(scenario["take"]["trajectory"])[:, 2]
    assert np.ptp(heading) > 0.05  # the take holds the turns, not only the start


# -------------------------------------------------------------------- the styled model


def test_switching_model_starts_a_stream_on_it_drawn_on_its_own_skeleton(scenario, styled_run):
    styled = scenario["styled"]
    skeleton = styled["skeleton"]
    if skeleton["name"] == "cmu21":
        from model.skeleton import CMU21

        assert skeleton["joints"] == list(CMU21.joints) and len(CMU21.joints) == 21
    after = styled_run["after_switch"]
    assert after["joints"] == len(skeleton["joints"]) and after["streams"] == 2
    assert after["bones"] == sum(p >= 0 for p in skeleton["parents"])  # 20 bones for cmu21: every one drawn
    sent = _sockets_sent(scenario)
    assert sent[1][0]["start"]["model"] == styled["bundle"] and sent[1][0]["start"]["seed"] == 7
    assert not any("style" in m for m in sent[0])  # the default model has no styles: none sent
    assert (styled_run["model_name"], styled_run["bundle"]) == (styled["name"], styled["bundle"])
    assert {f["model"] for f in styled_run["log"]} == {styled["name"]}
    assert [f["index"] for f in styled_run["log"][:20]] == list(range(20))  # a new stream, from frame 0
    panel = styled_run["panel"]
    assert styled["name"] in panel["model"]


def test_the_licence_is_shown_and_a_non_commercial_one_says_so(scenario, styled_run):
    """The styled model's licence beside its name; CC-BY-NC*: a "non-commercial use only" note;
    NOASSERTION (a bundle that states none, like the early probe bundle): "licence not stated"."""
    license_ = scenario["styled"]["license"]
    panel = styled_run["panel"]
    assert styled_run["license"] == license_
    if license_ == "NOASSERTION":
        assert panel["license"] == "licence not stated" and "NOASSERTION" in panel["nc_note"]
        assert not styled_run["non_commercial"]
    else:
        assert panel["license"] == license_
    assert scenario["non_commercial_rule"] == LICENCES  # the page's rule, on the ids it may meet
    if NON_COMMERCIAL.search(license_):
        assert styled_run["non_commercial"] and panel["nc_note"].startswith("non-commercial use only")
        assert license_ in panel["nc_note"]
    elif license_ != "NOASSERTION":
        assert panel["nc_note"] is None


def test_a_style_key_changes_the_style_within_the_ramp(scenario, styled_run):
    """The number key of a style: the first control message sent after it carries ``"style"`` (from
    its first control on, frame f = the key's nextFrame); by the page's frame log, frames before f
    are wholly in the old style, f starts the ramp, frame f + ramp_frames is wholly in the new one,
    within ramp_frames + frames_per_step frames of the key press, and every frame kept coming, in
    order, at the model's frame rate."""
    styled, run = scenario["styled"], styled_run
    ramp, k_step, styles = styled["style"]["ramp_frames"], run["frames_per_step"], styled["styles"]
    start, target = run["start_style"], run["target"]
    assert start == styled["style"]["default"] and target in styles and target != start
    assert k_step >= 1
    press = next(p for p in run["key_log"] if p["code"] == run["key"])
    assert press["style"] == target
    f = press["nextFrame"]
    assert run["changes"] == [{"style": target, "from": start, "frame": f, "t": run["changes"][0]["t"],
                               "input": "keyboard"}]
    # what went over the wire: the first control message after the key carries the style
    first, index = None, 0
    for m in _sockets_sent(scenario)[1][1:]:
        if "controls" in m:
            if "style" in m:
                assert first is None, "one style change, sent once"
                first = (index, m["style"])
            index += sum(seg["frames"] for seg in m["controls"])
    assert first == (f, target)
    # the frame log: the style in force per frame
    log = {e["index"]: e for e in run["log"]}
    span = range(max(f - 10, 0), f + ramp + k_step + 10)
    assert all(i in log for i in span)  # every frame of the change came
    for i in span:
        e = log[i]
        if i < f:
            assert (e["style"], e["styleWeight"], e["styleInForce"]) == (start, 1, start), e
        else:
            assert e["style"] == target and e["styleFrom"] == start, e
            assert e["styleWeight"] == pytest.approx(min(1.0, (i - f) / ramp) if ramp else 1.0), e
    wholly = min(i for i in span if log[i]["styleInForce"] == target)
    assert wholly - press["nextFrame"] <= ramp + k_step  # the change took effect within the stated ramp
    assert all(log[i]["styleInForce"] == target for i in span if i >= wholly)
    assert all(log[i]["styleInForce"] in (start, None) for i in span if i < wholly)
    # frames kept coming at the model's frame rate through the change
    window = [log[i] for i in span]
    assert [e["index"] for e in window] == list(span)
    ok, rate = _rate_ok(window, styled["fps"])
    assert ok, rate
    # and the page shows it: the style in the panel, its button pressed, no ramp left
    assert run["style_now"] == target and run["ramp_now"] is None
    assert run["panel"]["style"] == target and not run["panel"]["style_row_hidden"]
    assert [b["style"] for b in run["panel"]["style_buttons"]] == styles
    assert [b["style"] for b in run["panel"]["style_buttons"] if b["pressed"]] == [target]


def test_the_styled_take_downloads_as_bvh_on_its_skeleton(scenario, styled_run, tmp_path):
    """POST /bvh with the stream's model: the file names the styled model's joints (cmu21: Hips,
    LeftUpLeg, ...) and bvhio reads it back to the frames the stream sent."""
    styled = scenario["styled"]
    assert re.search(r"^ROOT Hips$", styled_run["bvh_text"], re.M) or styled["skeleton"]["name"] != "cmu21"
    _check_take_bvh(styled_run, styled, tmp_path)
    assert math.isclose(1.0 / styled["fps"], float(re.search(r"^Frame Time: (\S+)$", styled_run["bvh_text"],
                                                                re.M).group(1)), rel_tol=1e-4)
