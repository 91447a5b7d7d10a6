"""``GET /demo``: the page's files are served from the package, offline, and reach only this server."""

from __future__ import annotations

import re
from pathlib import Path

DEMO = Path(__file__).resolve().parents[2] / "service" / "static" / "demo"


async def test_the_page_and_its_files_are_served_with_a_self_only_policy(http_app):
    async with http_app() as (app, client):
        page = await client.get("/demo")
        script = await client.get("/demo/demo.js")
        style = await client.get("/demo/demo.css")
        missing = await client.get("/demo/three.min.js")
        traversal = await client.get("/demo/..%2Fapp.py")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert page.text == (DEMO / "index.html").read_text()
    assert script.status_code == 200 and script.headers["content-type"].startswith("text/javascript")
    assert style.status_code == 200 and style.headers["content-type"].startswith("text/css")
    csp = page.headers["content-security-policy"]
    assert "default-src 'none'" in csp and "connect-src 'self'" in csp and "script-src 'self'" in csp
    assert missing.status_code == 404 and missing.json()["code"] == "not_found"
    assert traversal.status_code == 404


def test_the_page_names_no_other_host():
    """No CDN, no font or analytics service: every URL in the files is relative to this server."""
    for path in DEMO.iterdir():
        text = path.read_text()
        assert not re.search(r"(?<![A-Za-z])(https?:)?//[A-Za-z0-9.-]+\.[A-Za-z]{2,}", text), path.name
        for ref in re.findall(r'(?:src|href)="([^"]+)"', text):
            assert ref.startswith("/demo/") or ref == "data:,", (path.name, ref)


def test_the_page_has_the_model_and_style_controls():
    """A model picker (filled from GET /v1/models), the licence beside the model's name with a
    non-commercial note, a style picker with its ramp, and the hooks a test reads."""
    html = (DEMO / "index.html").read_text()
    script = (DEMO / "demo.js").read_text()
    ids = set(re.findall(r'\bid="([^"]+)"', html))
    assert {"model-picker", "model", "license", "nc-note", "style-row", "styles", "ramp", "style", "download"} <= ids
    assert re.search(r'<select id="model-picker"', html)
    assert re.search(r'<p id="nc-note"[^>]*\bhidden\b', html) and re.search(r'<div id="style-row" hidden', html)
    assert re.search(r'<progress id="ramp"', html)
    assert 'fetch("/v1/models"' in script  # the served models
    assert "startMsg.model = " in script and "msg.style = pendingStyle.style" in script  # start names it; a change rides on controls
    assert re.search(r"body = \{ session_id: state\.session, model: ", script)  # POST /bvh on the stream's skeleton
    assert "Digit|Numpad" in script and "non-commercial use only" in script and "CC-BY-NC" in script
    for hook in ("modelName", "modelBundle", "license", "nonCommercial", "joints", "bones", "styles", "rampFrames",
                 "framesPerStep", "style", "styleInForce", "ramp", "styleChanges", "drops", "selectModel", "setStyle"):
        assert re.search(rf"\b(state\.)?{hook}\b\s*[:=]", script), hook
    for field in ("style", "styleFrom", "styleWeight", "styleInForce", "model"):  # the per-frame log
        assert re.search(rf"state\.log\.push\(\{{[^}}]*\b{field}\b", script), field


def test_the_help_names_the_style_keys():
    html = (DEMO / "index.html").read_text()
    help_ = html[html.index('<p id="help">'):]
    assert "style-help" in help_ and "LB / RB style" in help_
