"""The review app: its JSON API and guards (Flask test client), and end to end in headless
Chromium with Playwright against a live server on 127.0.0.1 (random free port).

The browser tests need Debian's chromium (/usr/bin/chromium, or $CLVIT_CHROMIUM): CI installs
it with .ci/install-browser.sh and the tests FAIL without it. For local work without a
browser, CLVIT_SKIP_BROWSER=1 skips them (the API tests still run).
"""

import http.client
import json
import os
import re
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from playwright.sync_api import expect, sync_playwright

from clvit.io import read_mask, write_image
from clvit.weak.project import Project
from clvit.weak.review import CSRF_HEADER, create_app, make_server

W, H = 160, 96
SCORES = [0.55, 0.95, 0.15, 0.75, 0.35, 0.85]  # frame_000 .. frame_005
CHROMIUM = os.environ.get("CLVIT_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
POST = {CSRF_HEADER: "1"}


def _line_mask(k: int) -> np.ndarray:
    mask = np.zeros((H, W), np.uint8)
    cv2.line(mask, (10 + 20 * k, 5), (30 + 15 * k, 90), 1, 4)
    return mask


@pytest.fixture()
def project_path(tmp_path):
    """A project of 6 small frames, each with a phase-1 prediction and a known score."""
    pool = tmp_path / "pool"
    rng = np.random.default_rng(0)
    for k in range(len(SCORES)):
        image = np.zeros((H, W, 3), np.uint8)
        image[..., 1], image[..., 2] = 90, 110
        image = np.clip(image + rng.normal(0, 8, image.shape), 0, 255).astype(np.uint8)
        cv2.line(image, (10 + 20 * k, 5), (30 + 15 * k, 90), (230, 230, 220), 2)
        write_image(pool / f"frame_{k:03d}.png", image)
    with Project.create(tmp_path / "proj", pool, site="testcave") as project:
        for k, frame in enumerate(project.frames(order="name")):
            project.record_prediction(frame.id, 1, "m.safetensors", _line_mask(k), SCORES[k])
    (tmp_path / "secret.txt").write_text("outside the project")
    return tmp_path / "proj"


@pytest.fixture()
def client(project_path):
    app = create_app(project_path, by="alice")
    yield app.test_client()
    app.extensions["clvit_project"].close()


def _id(project_path, name: str) -> int:
    with Project.open(project_path) as project:
        return project.frame(name).id


def _status(project_path, name: str) -> str:
    with Project.open(project_path) as project:
        return project.frame(name).status


# ==================================================================== API (no browser)
def test_frames_sorted_by_confidence_both_ways(client):
    names = [f["name"] for f in client.get("/api/frames?status=predicted&order=score_desc").json["frames"]]
    assert names == ["frame_001", "frame_005", "frame_003", "frame_000", "frame_004", "frame_002"]
    names = [f["name"] for f in client.get("/api/frames?order=score_asc").json["frames"]]
    assert names[0] == "frame_002" and names[-1] == "frame_001"
    assert client.get("/api/frames?status=bogus").status_code == 400


def test_decide_undo_and_label_through_the_api(client, project_path):
    fid = _id(project_path, "frame_001")
    r = client.post(f"/api/frames/{fid}/decision", json={"action": "accept"}, headers=POST)
    assert r.status_code == 200 and r.json["frame"]["status"] == "accepted" and r.json["counts"]["accepted"] == 1
    assert _status(project_path, "frame_001") == "accepted"
    r = client.post("/api/undo", json={"frame_id": None}, headers=POST)
    assert r.json["frame"]["status"] == "predicted" and _status(project_path, "frame_001") == "predicted"
    shapes = [{"type": "polyline", "points": [[20.5, 50.5], [140.5, 50.5]], "width_px": 5}]
    r = client.post(f"/api/frames/{fid}/label", json={"shapes": shapes, "base": "empty"}, headers=POST)
    assert r.status_code == 200 and r.json["frame"]["status"] == "hand_labelled"
    with Project.open(project_path) as project:
        frame = project.frame(fid)
        mask = read_mask(project.label_mask_path(frame))
        assert frame.label_source == "polyline" and frame.label_geometry["shapes"][0]["width_px"] == 5
    assert (
        mask[48:53, 80].all() and mask[47, 80] == 0 and mask[53, 80] == 0 and mask.sum() == 5 * 121 + 2 * (5 + 3)
    )  # + round caps


def test_bad_requests_are_refused(client, project_path):
    fid = _id(project_path, "frame_000")
    url = f"/api/frames/{fid}/decision"
    assert client.post(url, json={"action": "accept"}).status_code == 403  # no custom header
    assert (
        client.post(url, json={"action": "accept"}, headers={**POST, "Origin": "http://evil.example"}).status_code
        == 403
    )  # other origin
    assert (
        client.post(url, json={"action": "accept"}, headers={**POST, "Sec-Fetch-Site": "cross-site"}).status_code == 403
    )
    assert client.post(url, data="action=accept", headers=POST).status_code == 415  # not JSON
    assert client.post(url, json=["accept"], headers=POST).status_code == 400
    assert client.post(url, json={"action": "delete"}, headers=POST).status_code == 400
    assert client.post("/api/frames/999/decision", json={"action": "accept"}, headers=POST).status_code == 404
    bad_shapes = {"shapes": [{"type": "polyline", "points": [[1, "x"]]}], "base": "empty"}
    r = client.post(f"/api/frames/{fid}/label", json=bad_shapes, headers=POST)
    assert r.status_code == 400 and "bad point" in r.json["error"]
    huge = {"shapes": [], "pad": "x" * (5 * 1024 * 1024)}
    assert client.post(f"/api/frames/{fid}/label", json=huge, headers=POST).status_code == 413
    assert client.get("/api/summary", headers={"Host": "attacker.example:8765"}).status_code == 403  # rebinding
    assert _status(project_path, "frame_000") == "predicted"  # nothing above changed the project


def test_only_files_of_the_project_are_served(client, project_path):
    fid = _id(project_path, "frame_000")
    assert client.get(f"/frames/{fid}/image").status_code == 200
    assert client.get(f"/frames/{fid}/overlay/prediction.png?w=80").mimetype == "image/png"
    assert client.get(f"/frames/{fid}/overlay/label.png").status_code == 404  # no hand label yet
    assert client.get(f"/frames/{fid}/overlay/..%2f..%2fsecret.txt").status_code == 404
    assert client.get("/frames/..%2f..%2fsecret.txt/image").status_code == 404
    # A database row that points outside the project (tampered) is refused, not followed.
    with sqlite3.connect(project_path / "project.db") as db:
        db.execute("UPDATE frames SET image = '../secret.txt' WHERE id = ?", (fid,))
    r = client.get(f"/frames/{fid}/image")
    assert r.status_code == 403 and b"outside the project" not in r.data


def test_page_gets_statuses_filters_and_colours_from_the_server(client):
    import html
    import re

    from clvit.weak.project import STATUSES

    page = client.get("/").get_data(as_text=True)
    config = json.loads(
        html.unescape(
            re.search(r'<script id="page-config" type="application/json">(.*?)</script>', page, re.S).group(1)
        )
    )
    assert sorted(config["statuses"]) == sorted(STATUSES)  # every status the database knows
    assert all(re.fullmatch(r"rgb\(\d+, \d+, \d+\)", v["colour"]) for v in config["statuses"].values())
    assert config["overlay"]["label"] == config["statuses"]["hand_labelled"]["colour"] == "rgb(255, 176, 0)"
    filters = {f["name"]: f for f in config["filters"]}
    assert filters["labelled"]["statuses"] == ["accepted", "hand_labelled"]
    # the "Show" menu is made from the same filters, and the script repeats none of it
    assert re.findall(r'<option value="(\w+)">', page)[:4] == [f["name"] for f in config["filters"]]
    script = client.get("/static/review.js").get_data(as_text=True)
    assert "hand_labelled" not in script and "rgb(255, 176, 0)" not in script and "#ffb000" not in script


def test_beyond_the_loopback_a_token_and_the_host_allow_list_are_required(project_path):
    app = create_app(project_path, by="alice", allowed_hosts=("192.0.2.7", "cave-pc"), token="s3cret")
    client = app.test_client(use_cookies=False)  # each request carries exactly the cookie it names
    here = {"Host": "192.0.2.7:8765"}
    assert client.get("/api/summary", headers=here).status_code == 401  # no token
    assert client.get("/?token=wrong", headers=here).status_code == 401
    r = client.get("/?token=s3cret", headers=here)  # the printed address
    assert r.status_code == 303 and "token" not in r.headers["Location"]  # leaves the address bar
    name, value = r.headers["Set-Cookie"].split(";")[0].split("=", 1)
    assert value == "s3cret" and "HttpOnly" in r.headers["Set-Cookie"] and "SameSite=Strict" in r.headers["Set-Cookie"]
    with_cookie = {**here, "Cookie": f"{name}={value}"}
    assert client.get("/api/summary", headers=with_cookie).status_code == 200
    assert client.get("/api/summary", headers={**here, "Cookie": f"{name}=s3cre\u00e9"}).status_code == 401
    fid = _id(project_path, "frame_001")
    url = f"/api/frames/{fid}/decision"
    assert client.post(url, json={"action": "accept"}, headers={**here, **POST}).status_code == 401
    # DNS rebinding: the expert's browser on a page whose name now points here. The Host is the
    # attacker's name (refused), and the browser sends that page no cookie of ours anyway.
    rebound = {"Host": "attacker.example:8765", "Origin": "http://attacker.example:8765", **POST}
    assert client.post(url, json={"action": "accept"}, headers=rebound).status_code == 403
    assert (
        client.post(url, json={"action": "accept"}, headers={**rebound, "Cookie": f"{name}={value}"}).status_code == 403
    )
    assert _status(project_path, "frame_001") == "predicted"
    r = client.post(url, json={"action": "accept"}, headers={**with_cookie, **POST, "Origin": "http://192.0.2.7:8765"})
    assert r.status_code == 200 and _status(project_path, "frame_001") == "accepted"
    app.extensions["clvit_project"].close()


def test_cli_review_listens_on_loopback_by_default_and_asks_a_token_beyond_it(project_path):
    from clvit.cli import build_parser

    args = build_parser().parse_args(["review", str(project_path)])
    assert (args.host, args.port) == ("127.0.0.1", 8765)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "clvit",
            "review",
            str(project_path),
            "--port",
            "0",
            "--host",
            "0.0.0.0",
            "--allow-host",
            "cave-pc.local",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        warning, banner = proc.stderr.readline(), proc.stderr.readline()
        assert warning.startswith("warning: listening on 0.0.0.0, not the loopback"), warning
        assert "cave-pc.local" in warning and "127.0.0.1" in warning  # the Host names it accepts
        port, token = re.search(r":(\d+)/\?token=([\w-]+)", banner).groups()

        def get(path, host="127.0.0.1", cookie=None):
            conn = http.client.HTTPConnection("127.0.0.1", int(port), timeout=30)
            conn.request("GET", path, headers={"Host": f"{host}:{port}", **({"Cookie": cookie} if cookie else {})})
            response = conn.getresponse()
            response.read()
            return response

        assert get("/api/summary").status == 401
        assert get(f"/?token={token}", host="evil.example").status == 403
        r = get(f"/?token={token}", host="cave-pc.local")
        assert r.status == 303
        cookie = r.getheader("Set-Cookie").split(";")[0]
        assert get("/api/summary", cookie=cookie).status == 200
    finally:
        proc.terminate()
        proc.wait(timeout=30)


# ==================================================================== browser
@pytest.fixture(scope="module")
def browser():
    if os.environ.get("CLVIT_SKIP_BROWSER") == "1":
        pytest.skip("CLVIT_SKIP_BROWSER=1")
    if not Path(CHROMIUM).is_file():
        pytest.fail(f"{CHROMIUM} missing: install it with .ci/install-browser.sh (or set CLVIT_SKIP_BROWSER=1)")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture()
def seen_requests():
    return []


@pytest.fixture()
def server_url(project_path, seen_requests):
    from flask import request

    server = make_server(project_path, "127.0.0.1", 0, by="alice")

    @server.app.after_request
    def _record(response):
        seen_requests.append((request.method, request.path, response.status_code))
        return response

    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_port}"
    server.shutdown()
    server.server_close()
    server.app.extensions["clvit_project"].close()


@pytest.fixture()
def page(browser, server_url):
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    _open(page, server_url)
    yield page
    context.close()
    assert not errors, errors


def _open(page, url):
    page.goto(url + "/")
    page.wait_for_selector("body[data-ready='1']")


def _card(page, name):
    return page.locator(".card", has=page.locator(".name", has_text=name))


def _wait_status(page, name, status):
    page.wait_for_selector(f".card[data-status='{status}'] .name:text-is('{name}')")


def _names(page):
    return page.locator(".card .name").all_inner_texts()


@pytest.mark.browser
def test_browser_accept_reject_undo_draw_and_reload(page, server_url, project_path, tmp_path):
    # Most confident first, the first card focused.
    assert _names(page) == ["frame_001", "frame_005", "frame_003", "frame_000", "frame_004", "frame_002"]
    assert page.locator(".card.focused .name").inner_text() == "frame_001"
    page.keyboard.press("a")  # accept frame_001, focus moves on
    page.keyboard.press("r")  # reject frame_005
    page.keyboard.press("a")  # accept frame_003 ...
    page.keyboard.press("u")  # ... and undo that
    page.wait_for_selector(".toast:has-text('Undone: frame_003')")  # the four requests ran, in order
    _wait_status(page, "frame_001", "accepted")
    _wait_status(page, "frame_005", "rejected")
    _wait_status(page, "frame_003", "predicted")
    assert [_status(project_path, n) for n in ("frame_001", "frame_005", "frame_003")] == [
        "accepted",
        "rejected",
        "predicted",
    ]
    assert page.locator("[data-count='accepted'] b").inner_text() == "1"

    # Least confident first.
    page.keyboard.press("o")
    expect(page.locator(".card .name").first).to_have_text("frame_002")

    # Draw the rejected frame's caveline as a polyline, 4 px wide.
    page.select_option("#filter", "rejected")
    expect(page.locator(".card")).to_have_count(1)
    page.keyboard.press("d")
    page.wait_for_selector("#editor:not([hidden])")
    assert page.input_value("#base") == "empty" and "active" in page.get_attribute("[data-tool=polyline]", "class")
    page.keyboard.press("[")
    page.keyboard.press("[")  # 6 -> 4 px
    assert page.inner_text("#width-value") == "4 px"
    box = page.locator("#canvas").bounding_box()
    clicks = [(0.1, 0.25), (0.5, 0.5), (0.9, 0.5)]
    for fx, fy in clicks:
        page.mouse.click(box["x"] + fx * box["width"], box["y"] + fy * box["height"])
    page.keyboard.press("Enter")
    page.screenshot(path=str(tmp_path / "editor.png"))
    page.keyboard.press("s")
    page.wait_for_selector("#editor", state="hidden")
    _wait_status(page, "frame_005", "hand_labelled")

    with Project.open(project_path) as project:
        frame = project.frame("frame_005")
        assert frame.status == "hand_labelled" and frame.label_source == "polyline" and frame.decided_by == "alice"
        [line] = frame.label_geometry["shapes"]
        assert line["width_px"] == 4 and len(line["points"]) == 3
        assert np.allclose(line["points"], [[fx * W, fy * H] for fx, fy in clicks], atol=1.5)
        mask = read_mask(project.label_mask_path(frame))
    assert mask[48, 100] == 1 and mask[48, 130] == 1 and mask[10, 100] == 0 and mask[80, 20] == 0

    # Reload: everything is still there (it came from the database).
    page.reload()
    page.wait_for_selector("body[data-ready='1']")
    page.select_option("#filter", "all")
    expect(page.locator(".card")).to_have_count(6)
    statuses = {
        n: page.locator(f".card:has(.name:text-is('{n}'))").get_attribute("data-status")
        for n in ("frame_001", "frame_005", "frame_003")
    }
    assert statuses == {"frame_001": "accepted", "frame_005": "hand_labelled", "frame_003": "predicted"}
    assert "/overlay/label.png" in _card(page, "frame_005").locator("img.overlay").get_attribute("src")
    page.screenshot(path=str(tmp_path / "grid.png"))


@pytest.mark.browser
def test_browser_brush_and_eraser_fix_a_prediction(page, project_path):
    # frame_001 (first card) is predicted: the editor starts from its prediction.
    page.keyboard.press("d")
    page.wait_for_selector("#editor:not([hidden])")
    assert page.input_value("#base") == "prediction"
    page.keyboard.press("e")  # eraser across the top half of the line
    box = page.locator("#canvas").bounding_box()
    to_screen = lambda x, y: (box["x"] + x / W * box["width"], box["y"] + y / H * box["height"])
    page.mouse.move(*to_screen(0, 20))
    page.mouse.down()
    for x in range(10, 161, 10):
        page.mouse.move(*to_screen(x, 20))
    page.mouse.up()
    page.keyboard.press("b")  # brush: a dot far from the line
    page.mouse.click(*to_screen(140.5, 80.5))
    page.keyboard.press("s")
    _wait_status(page, "frame_001", "hand_labelled")
    with Project.open(project_path) as project:
        frame = project.frame("frame_001")
        label = read_mask(project.label_mask_path(frame))
        prediction = read_mask(project.prediction_mask_path(frame))
        assert frame.label_source == "brush" and frame.label_geometry["base"] == "prediction"
    assert prediction[20].any() and not label[18:23].any()  # erased where the eraser went
    assert np.array_equal(label[40:70], prediction[40:70])  # kept elsewhere
    assert label[80, 140] == 1 and prediction[80, 140] == 0  # the brush dot


@pytest.mark.browser
def test_browser_two_tabs_share_the_database(page, browser, server_url, project_path):
    tab_b = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
    _open(tab_b, server_url)
    page.keyboard.press("a")  # tab A: accept frame_001
    _wait_status(page, "frame_001", "accepted")
    tab_b.keyboard.press("j")
    tab_b.keyboard.press("r")  # tab B (opened before): reject frame_005
    _wait_status(tab_b, "frame_005", "rejected")
    page.keyboard.press("Control+z")  # tab A: undo = the expert's last decision, B's reject
    page.wait_for_selector(".toast:has-text('frame_005')")
    assert _status(project_path, "frame_005") == "predicted" and _status(project_path, "frame_001") == "accepted"
    tab_b.keyboard.press("a")  # tab B: accept frame_003 (its focus moved on)
    _wait_status(tab_b, "frame_003", "accepted")
    tab_b.evaluate("window.dispatchEvent(new Event('focus'))")  # B comes back into view: it refreshes
    _wait_status(tab_b, "frame_005", "predicted")
    _wait_status(tab_b, "frame_001", "accepted")
    with Project.open(project_path) as project:
        assert project.status_counts()["accepted"] == 2
        log = [(d.action, project.frame(d.frame_id).name, d.undone_by) for d in project.decisions()]
    assert log == [("accept", "frame_001", None), ("reject", "frame_005", "alice"), ("accept", "frame_003", None)]
    tab_b.context.close()


@pytest.mark.browser
def test_browser_cannot_reach_files_outside_the_project(page, server_url):
    host, port = server_url.removeprefix("http://").split(":")
    for path in (
        "/frames/1/image/../../../secret.txt",
        "/static/../../secret.txt",
        "/static/..%2f..%2fsecret.txt",
        "/frames/1/overlay/..%2f..%2f..%2fsecret.txt.png",
        "/project.db",
        "/static/../project.db",
    ):
        conn = http.client.HTTPConnection(host, int(port), timeout=10)
        conn.request("GET", path)  # sent as is: no client-side clean-up of the path
        response = conn.getresponse()
        body = response.read()
        assert response.status in (403, 404), path
        assert b"outside the project" not in body and b"SQLite" not in body, path


@pytest.mark.browser
def test_browser_a_page_on_another_origin_cannot_decide(page, server_url, project_path, seen_requests):
    """The attack a local server must resist: a web page the expert visits posts to it."""
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    class EvilPage(BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(b"<html><body>another site</body></html>")

        def log_message(self, *args):
            pass

    evil = ThreadingHTTPServer(("127.0.0.1", 0), EvilPage)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    try:
        page.goto(f"http://127.0.0.1:{evil.server_port}/")
        fid = _id(project_path, "frame_000")
        results = page.evaluate(
            """async (url) => {
            const out = [];
            try {  // with the custom header: needs a CORS preflight the app never grants
                const r = await fetch(url, {method: 'POST', body: '{"action": "accept"}',
                    headers: {'X-Clvit-Review': '1', 'Content-Type': 'application/json'}});
                out.push(r.status);
            } catch (e) { out.push('blocked'); }
            // A "simple" request (no preflight) reaches the server, which refuses it (and its
            // answer is withheld from the page by Cross-Origin-Resource-Policy).
            try {
                await fetch(url, {method: 'POST', mode: 'no-cors', body: '{"action": "accept"}',
                                  headers: {'Content-Type': 'text/plain'}});
            } catch (e) { /* expected */ }
            out.push('sent');
            return out;
        }""",
            f"{server_url}/api/frames/{fid}/decision",
        )
    finally:
        evil.shutdown()
        evil.server_close()
    assert results == ["blocked", "sent"]
    decision_url = f"/api/frames/{fid}/decision"
    assert ("POST", decision_url, 403) in seen_requests  # reached the app, refused
    assert not any(m == "POST" and p == decision_url and code == 200 for m, p, code in seen_requests)
    assert _status(project_path, "frame_000") == "predicted"
    with Project.open(project_path) as project:
        assert project.decisions() == []
