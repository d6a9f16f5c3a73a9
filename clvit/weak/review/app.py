"""The review app: a local web page where the expert sorts predictions and draws hand labels.

    from clvit.weak.review import create_app, serve
    serve("proj", host="127.0.0.1", port=8765)     # what `clvit review PROJ` runs

The page (templates/review.html, static/review.js, static/review.css beside this file: plain
files, no build step, nothing from the internet) shows the frames in a grid with their predicted caveline
overlaid, sorted by confidence; the keyboard drives it (a accept, r reject, u undo, j/k move,
d draw). Every action is one JSON request that goes straight to the project's SQLite database
and returns the frame as the database now has it: the app keeps no state of its own, so
several tabs (or a tab and a `clvit weak` command) work on the same project safely.

JSON API (all POST bodies are JSON and need the header ``X-Clvit-Review: 1``)::

    GET  /api/summary                      project, site, phase, expert, counts, frame width/height
    GET  /api/frames?status=S&order=O      {"frames": [frame...], "counts": {...}}
         S: predicted|rejected|accepted|hand_labelled|unlabelled|labelled|all (comma-separated)
         O: score_desc (most confident first) | score_asc | name
    GET  /api/frames/<id>                  one frame, with its label geometry
    POST /api/frames/<id>/decision         {"action": "accept" | "reject"}
    POST /api/frames/<id>/label            {"shapes": [...], "base": "empty"|"prediction"|"label"}
    POST /api/undo                         {"frame_id": <id> | null}  (null: my last decision)
    GET  /frames/<id>/image[?w=PX]         the frame (resized to PX wide as JPEG if asked)
    GET  /frames/<id>/overlay/<kind>.png   kind prediction|label: the mask as a coloured
                                           transparent PNG to lay over the image

What the page names and colours (statuses, filters, counts, overlay colours) comes from
`page_config()`, injected into the page as JSON, so it is written once, here.

Shapes are the geometry of clvit.weak.formats.shapes (polylines with a width in px, the eraser as
``"erase": true``); the server draws them with `render_caveline_mask` and saves the mask and
the shapes with `Project.save_hand_label`.

Safety: files are only ever found from a frame id through the database, and every path is
checked to stay inside the project; requests whose Host is not a name the server listens by
are refused (DNS rebinding); beyond the loopback every request also needs a token, printed
once in the address to open and kept as an HttpOnly, SameSite=Strict cookie after; POSTs need
the custom header (a web page on another site cannot send it
without a CORS preflight this server never grants), a same-origin Origin and a JSON body of
at most MAX_BODY_BYTES.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import os
import secrets
import socket
import sys
import threading
import webbrowser
from pathlib import Path

import cv2
import numpy as np
from flask import Flask, abort, jsonify, redirect, render_template, request, send_file
from werkzeug.exceptions import HTTPException

from ...errors import ClvitError
from ...io import image_size, read_image, read_mask
from ..formats.shapes import render_caveline_mask, validate_shapes
from ..project import STATUSES, Project

MAX_BODY_BYTES = 4 * 1024 * 1024
MAX_FRAME_ID = 2**63 - 1  # SQLite's INTEGER
CSRF_HEADER = "X-Clvit-Review"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
STATUS_FILTERS = {"labelled": ("accepted", "hand_labelled"), "all": STATUSES, **{s: (s,) for s in STATUSES}}
# Caveline colours, RGB: predictions magenta, hand labels amber (both stand out on blue-green water).
OVERLAY_RGB = {"prediction": (255, 43, 214), "label": (255, 176, 0)}
# Each status as the page names and colours it (badges, counts, card marks).
STATUS_VIEW = {
    "unlabelled": {"text": "no prediction", "count": None, "rgb": (147, 161, 173)},
    "predicted": {"text": "to review", "count": "to review", "rgb": (200, 140, 255)},
    "accepted": {"text": "accepted", "count": "accepted", "rgb": (52, 199, 123)},
    "rejected": {"text": "rejected", "count": "rejected", "rgb": (255, 92, 92)},
    "hand_labelled": {"text": "hand label", "count": "hand", "rgb": OVERLAY_RGB["label"]},
}
# The page's "Show" choices, in the order the f key steps through them.
PAGE_FILTERS = {
    "predicted": {
        "text": "To review",
        "empty": "Nothing left to review. Press f to see the rejected frames and draw their caveline.",
    },
    "rejected": {"text": "Rejected (to draw)", "empty": "No rejected frames."},
    "labelled": {"text": "Labelled", "empty": "No labelled frames yet."},
    "all": {"text": "All frames", "empty": "The project has no frames."},
}
_CSP = (
    "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; script-src 'self'; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)


def create_app(
    project_path: str | os.PathLike,
    by: str = "expert",
    allowed_hosts: tuple[str, ...] = LOOPBACK_NAMES,
    token: str | None = None,
) -> Flask:
    """The Flask app for one project. `by` is the expert name recorded with each decision;
    `allowed_hosts`: host names the Host header may carry; `token`: when set, every request
    needs it, as the cookie that opening ``/?token=TOKEN`` once sets (for --host beyond the
    loopback, where the Host allow-list alone cannot tell the expert from a page that
    rebinds its name to this address)."""
    project = Project.open(project_path)
    app = Flask(__name__)
    app.config.update(MAX_CONTENT_LENGTH=MAX_BODY_BYTES)
    app.json.sort_keys = False
    app.extensions["clvit_project"] = project
    app.config["CLVIT_HOSTS"] = tuple(allowed_hosts)
    expert = str(by) or "expert"
    # One cookie name per token, so two review servers on one machine keep their own.
    cookie_name = "clvit_review_" + hashlib.sha256((token or "").encode()).hexdigest()[:8]

    # ---------------------------------------------------------------- guards
    @app.before_request
    def _guard():
        if _host_name(request.host) not in allowed_hosts:
            return _error(
                403,
                f"host {request.host!r} refused: open the app at http://127.0.0.1, or name the host with --allow-host",
            )
        if token is not None and not _same(request.cookies.get(cookie_name), token):
            if request.method == "GET" and _same(request.args.get("token"), token):
                response = redirect(request.path, code=303)  # the token leaves the address bar and history
                response.set_cookie(cookie_name, token, httponly=True, samesite="Strict")
                return response
            return _error(401, "token missing or wrong: open the address 'clvit review' printed")
        if request.method not in ("GET", "HEAD"):
            if request.headers.get(CSRF_HEADER) != "1":
                return _error(403, f"missing {CSRF_HEADER} header")
            origin = request.headers.get("Origin")
            if origin is not None and origin != request.host_url.rstrip("/"):
                return _error(403, f"origin {origin!r} refused")
            if request.headers.get("Sec-Fetch-Site", "same-origin") not in ("same-origin", "none"):
                return _error(403, "cross-site request refused")
            if not request.is_json:
                return _error(415, "expected a JSON body (Content-Type: application/json)")

    @app.after_request
    def _headers(response):
        response.headers["Content-Security-Policy"] = _CSP
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["X-Frame-Options"] = "DENY"
        response.headers["Referrer-Policy"] = "no-referrer"
        response.headers["Cross-Origin-Resource-Policy"] = "same-origin"
        if request.path.startswith("/api/") or "/overlay/" in request.path:
            response.headers["Cache-Control"] = "no-store"  # the database is the truth, not a cache
        return response

    @app.errorhandler(ClvitError)
    def _clvit_error(e):
        return _error(400, str(e))

    @app.errorhandler(HTTPException)
    def _http_error(e):
        return _error(e.code or 500, e.description or e.name)

    # ---------------------------------------------------------------- pages and data
    @app.get("/")
    def index():
        return render_template("review.html", site=project.config.get("site", ""), expert=expert, page=page_config())

    @app.get("/api/summary")
    def summary():
        frames = project.frames(limit=1)
        width = height = None
        if frames:
            height, width = _image_size(project, frames[0])
        return jsonify(
            project=project.root.name,
            site=project.config.get("site"),
            phase=project.current_phase,
            expert=expert,
            counts=project.status_counts(),
            width=width,
            height=height,
        )

    @app.get("/api/frames")
    def frames():
        statuses = []
        for name in (request.args.get("status") or "predicted").split(","):
            if name not in STATUS_FILTERS:
                return _error(400, f"status {name!r}: expected one of {', '.join(STATUS_FILTERS)}")
            statuses += [s for s in STATUS_FILTERS[name] if s not in statuses]
        order = request.args.get("order", "score_desc")
        latest = {}
        for p in project.predictions():  # ordered by frame, phase: the last one wins
            latest[p.frame_id] = p
        rows = project.frames(status=statuses, order=order)
        return jsonify(frames=[_frame_json(f, latest.get(f.id)) for f in rows], counts=project.status_counts())

    @app.get("/api/frames/<int:frame_id>")
    def frame(frame_id: int):
        f = _frame_or_404(project, frame_id)
        return jsonify(_frame_json(f, project.prediction(f), geometry=True))

    # ---------------------------------------------------------------- actions
    @app.post("/api/frames/<int:frame_id>/decision")
    def decision(frame_id: int):
        body = _json_body()
        action = body.get("action")
        if action not in ("accept", "reject"):
            return _error(400, "action must be 'accept' or 'reject'")
        _frame_or_404(project, frame_id)
        f = project.decide(frame_id, action, by=expert)
        return jsonify(frame=_frame_json(f, project.prediction(f)), counts=project.status_counts())

    @app.post("/api/frames/<int:frame_id>/label")
    def label(frame_id: int):
        body = _json_body()
        f = _frame_or_404(project, frame_id)
        height, width = _image_size(project, f)
        shapes = validate_shapes(body.get("shapes"), width, height)
        base_kind = body.get("base", "empty")
        geometry = {"source": "review", "width": width, "height": height, "base": base_kind}
        if base_kind == "empty":
            base = None
        elif base_kind == "prediction":
            prediction = project.prediction(f)
            if prediction is None:
                return _error(400, f"frame {f.name} has no prediction to start from")
            base, geometry["base_phase"] = _frame_sized_mask(project, f, prediction.mask), prediction.phase
        elif base_kind == "label":
            if f.status != "hand_labelled":
                return _error(400, f"frame {f.name} has no hand label to start from")
            base, geometry["base_label"] = _frame_sized_mask(project, f, f.label), f.label
        else:
            return _error(400, "base must be 'empty', 'prediction' or 'label'")
        mask = render_caveline_mask(shapes, width, height, base=base)
        geometry["shapes"] = shapes
        plain_lines = base is None and all(s["type"] == "polyline" and not s["erase"] for s in shapes)
        f = project.save_hand_label(
            f.id, mask, by=expert, source="polyline" if plain_lines else "brush", geometry=geometry
        )
        return jsonify(
            frame=_frame_json(f, project.prediction(f)), counts=project.status_counts(), pixels=int(mask.sum())
        )

    @app.post("/api/undo")
    def undo():
        body = _json_body()
        frame_id = body.get("frame_id")
        if frame_id is not None and (isinstance(frame_id, bool) or not isinstance(frame_id, int)):
            return _error(400, "frame_id must be a frame id or null")
        if frame_id is not None:
            _frame_or_404(project, frame_id)
        f = project.undo(by=expert, frame_id=frame_id)
        return jsonify(frame=_frame_json(f, project.prediction(f)) if f else None, counts=project.status_counts())

    # ---------------------------------------------------------------- files (by frame id only)
    @app.get("/frames/<int:frame_id>/image")
    def image(frame_id: int):
        f = _frame_or_404(project, frame_id)
        path = _inside_project(project, f.image)
        image_size(path)  # from the header: a bomb is refused before the browser or we decode it
        width = request.args.get("w", type=int)
        if not width:
            return send_file(path, max_age=3600)
        rgb = read_image(path)
        small = _resize_to_width(rgb, width, cv2.INTER_AREA)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
        return app.response_class(buf.tobytes(), mimetype="image/jpeg", headers={"Cache-Control": "max-age=3600"})

    @app.get("/frames/<int:frame_id>/overlay/<kind>.png")
    def overlay(frame_id: int, kind: str):
        f = _frame_or_404(project, frame_id)
        if kind == "prediction":
            prediction = project.prediction(f)
            rel = prediction.mask if prediction else None
        elif kind == "label":
            rel = f.label if f.status == "hand_labelled" else None
        else:
            abort(404)
        if rel is None:
            abort(404, f"frame {f.name} has no {kind} mask")
        path = _inside_project(project, rel)
        image_size(path, "mask image")
        mask = read_mask(path)
        return app.response_class(
            _overlay_png(mask, OVERLAY_RGB[kind], request.args.get("w", type=int)), mimetype="image/png"
        )

    return app


def page_config() -> dict:
    """What the page shows, as JSON: statuses (text, colour), filters in menu order (name, text,
    statuses, the text when nothing matches), the counts line, and the overlay colours the
    server draws masks in."""
    css = "rgb({}, {}, {})".format
    return {
        "statuses": {s: {"text": v["text"], "colour": css(*v["rgb"])} for s, v in STATUS_VIEW.items()},
        "filters": [
            {"name": name, **view, "statuses": list(STATUS_FILTERS[name])}  # a list: the order matters
            for name, view in PAGE_FILTERS.items()
        ],
        "counts": [[s, v["count"]] for s, v in STATUS_VIEW.items() if v["count"]] + [["total", "frames"]],
        "overlay": {kind: css(*rgb) for kind, rgb in OVERLAY_RGB.items()},
    }


def _same(given: str | None, token: str) -> bool:
    """`given` is the token (compared in constant time, so timing tells nothing)."""
    return given is not None and hmac.compare_digest(given.encode("utf-8", "replace"), token.encode())


def _error(status: int, message: str):
    response = jsonify(error=message)
    response.status_code = status
    return response


def _json_body() -> dict:
    try:
        body = request.get_json(silent=True)
    except RecursionError:  # the JSON parser recurses once per nesting level
        abort(400, "JSON nested too deeply")
    if not isinstance(body, dict):
        abort(400, "expected a JSON object")
    return body


def _host_name(host: str) -> str:
    """'127.0.0.1:8765' -> '127.0.0.1', '[::1]:8765' -> '::1'."""
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def _frame_or_404(project: Project, frame_id: int):
    if not 0 <= frame_id <= MAX_FRAME_ID:
        abort(400, f"frame id {str(frame_id)[:30]} out of range")
    try:
        return project.frame(int(frame_id))
    except ClvitError:
        abort(404, f"no frame {frame_id}")


def _inside_project(project: Project, relpath: str) -> Path:
    """The file a database row names, refused if it leaves the project or is missing."""
    try:
        path = project.path(relpath)
    except ClvitError:
        abort(403, "path leaves the project folder")
    if not path.is_file():
        abort(404, "file missing from the project")
    return path


def _image_size(project: Project, frame) -> tuple[int, int]:
    """(height, width) of a frame's image as decoded (EXIF orientation applied, which its header
    does not say); the header's size is checked before anything is decoded."""
    path = _inside_project(project, frame.image)
    image_size(path)
    return read_image(path).shape[:2]


def _frame_sized_mask(project: Project, frame, relpath: str) -> np.ndarray:
    """A stored mask of the frame, its size checked against the frame's before it is decoded."""
    path = _inside_project(project, relpath)
    if image_size(path, "mask image")[::-1] != _image_size(project, frame):
        abort(400, f"frame {frame.name}: stored mask is not the frame's size")
    return read_mask(path)


def _frame_json(frame, prediction=None, geometry: bool = False) -> dict:
    out = {
        "id": frame.id,
        "name": frame.name,
        "status": frame.status,
        "phase": frame.phase,
        "score": frame.score,
        "decided_by": frame.decided_by,
        "decided_at": frame.decided_at,
        "label_source": frame.label_source,
        "has_prediction": prediction is not None,
        "prediction_phase": prediction.phase if prediction else None,
        "has_label": frame.status == "hand_labelled",
        # Changes whenever what the overlay shows changes, so the browser reloads it.
        "version": f"{frame.status}-{frame.decided_at}-{prediction.phase if prediction else 0}",
    }
    if geometry:
        out["geometry"] = frame.label_geometry
    return out


def _resize_to_width(image: np.ndarray, width: int, interpolation: int) -> np.ndarray:
    h, w = image.shape[:2]
    width = max(16, min(int(width), w))
    if width == w:
        return image
    return cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=interpolation)


def _overlay_png(mask: np.ndarray, rgb: tuple[int, int, int], width: int | None) -> bytes:
    """The mask as an RGBA PNG: the caveline in colour, everything else transparent. When
    shrunk for a thumbnail, thin lines keep a visible alpha instead of vanishing."""
    alpha = (mask > 0).astype(np.float32)
    if width:
        alpha = _resize_to_width(alpha, width, cv2.INTER_AREA)
        alpha = np.minimum(alpha * 3.0, 1.0)
    rgba = np.zeros(alpha.shape + (4,), np.uint8)
    rgba[..., 0], rgba[..., 1], rgba[..., 2] = rgb[2], rgb[1], rgb[0]  # OpenCV writes BGRA
    rgba[..., 3] = np.round(alpha * 255).astype(np.uint8)
    ok, buf = cv2.imencode(".png", rgba)
    return buf.tobytes()


# -------------------------------------------------------------------- serving
def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def accepted_host_names(host: str, allow_hosts: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The names the Host header may carry for a server listening on `host`: the loopback
    names on the loopback; on every interface (0.0.0.0, ::) those and this machine's name
    and addresses; else `host` itself; plus `allow_hosts` (--allow-host)."""
    names = [host]
    if is_loopback(host):
        names += LOOPBACK_NAMES
    elif host in ("0.0.0.0", "::", ""):
        names += LOOPBACK_NAMES
        machine = socket.gethostname()
        names.append(machine)
        try:  # /etc/hosts or DNS; a machine without a resolvable name still has the others
            names += sorted({info[4][0] for info in socket.getaddrinfo(machine, None)})
        except OSError:
            pass
    return tuple(dict.fromkeys(n for n in names + list(allow_hosts) if n))


def make_server(
    project_path: str | os.PathLike,
    host: str = "127.0.0.1",
    port: int = 8765,
    by: str = "expert",
    allow_hosts: tuple[str, ...] = (),
):
    """A threaded WSGI server for the app, bound but not yet serving (`.serve_forever()`);
    port 0 picks a free port (`.server_port`). Beyond the loopback it asks a fresh token
    (`.clvit_token`), and accepts only the Host names of `accepted_host_names`."""
    from werkzeug.serving import WSGIRequestHandler
    from werkzeug.serving import make_server as werkzeug_server

    class QuietHandler(WSGIRequestHandler):
        def log_request(self, code="-", size="-"):  # one line per thumbnail would drown the terminal
            if str(code).startswith("5"):
                super().log_request(code, size)

    token = None if is_loopback(host) else secrets.token_urlsafe(24)
    app = create_app(project_path, by=by, allowed_hosts=accepted_host_names(host, tuple(allow_hosts)), token=token)
    try:
        server = werkzeug_server(host, port, app, threaded=True, request_handler=QuietHandler)
    except OSError as e:
        app.extensions["clvit_project"].close()
        raise ClvitError(f"{host}:{port}: cannot listen ({e.strerror or e}); try another --port, or --port 0") from None
    server.clvit_token = token
    report_error = server.handle_error

    def handle_error(request, client_address):
        # a browser that hangs up, or a connection cut by Ctrl-C at shutdown, is no server error
        if not isinstance(sys.exc_info()[1], OSError):
            report_error(request, client_address)

    server.handle_error = handle_error
    return server


def serve(
    project_path: str | os.PathLike,
    host: str = "127.0.0.1",
    port: int = 8765,
    open_browser: bool = False,
    by: str = "expert",
    allow_hosts: tuple[str, ...] = (),
) -> None:
    """Serve the review app until Ctrl+C. Listens on the loopback unless `host` says otherwise;
    then the address printed (once) carries the token every request needs."""
    server = make_server(project_path, host, port, by=by, allow_hosts=allow_hosts)
    names = server.app.config.get("CLVIT_HOSTS", ())
    if server.clvit_token:
        sys.stderr.write(
            f"warning: listening on {host}, not the loopback: whoever has the address below can see "
            f"and change the project; Host names accepted: {', '.join(names)} (add one with "
            "--allow-host)\n"
        )
    shown = socket.gethostname() if host in ("0.0.0.0", "::", "") else f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{server.server_port}/"
    if server.clvit_token:
        url += f"?token={server.clvit_token}"
    sys.stderr.write(f"clvit review: {url}  (expert {by!r}; Ctrl+C to stop)\n")
    if open_browser:
        threading.Timer(0.5, webbrowser.open, args=(url,)).start()
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        server.app.extensions["clvit_project"].close()


__all__ = [
    "create_app",
    "make_server",
    "serve",
    "is_loopback",
    "accepted_host_names",
    "page_config",
    "MAX_BODY_BYTES",
    "CSRF_HEADER",
]
