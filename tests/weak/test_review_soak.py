"""Soak test of the review app: several clients deciding, undoing and drawing at once against a
live server, which is restarted once and killed with SIGKILL once in the middle of their writes.

Afterwards the database passes SQLite's integrity check, every request that got a 200 is in
the decision log exactly once (and every undo that got a 200 shows), nothing is logged that no
request asked for, each frame's status is what its log says, and every hand label a row names
is on disk. Each client owns its frames, so it knows what each of them must end as; a frame
whose request got no answer (the server died under it) is left alone after that, since the
client cannot know whether that request was committed.
"""

from __future__ import annotations

import http.client
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from clvit.io import write_image
from clvit.weak.project import Project
from clvit.weak.review import CSRF_HEADER

CLIENTS, FRAMES_PER_CLIENT, OPS_PER_CLIENT = 4, 6, 400
W, H = 32, 24
STATUS_OF = {"accept": "accepted", "reject": "rejected", "hand_label": "hand_labelled"}
# A shell that starts the tests in the background leaves SIGINT ignored, and Python then sets no
# KeyboardInterrupt handler: the server restores it, so the clean restart below is a Ctrl-C.
SERVE = (
    "import signal, sys\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"
    "from clvit.weak.review import make_server\n"
    "server = make_server(sys.argv[1], port=int(sys.argv[2]), by='soak')\n"
    "print(server.server_port, flush=True)\n"
    "try:\n    server.serve_forever()\nexcept KeyboardInterrupt:\n    pass\n"
    "server.server_close()\nserver.app.extensions['clvit_project'].close()\n"
)


class Server:
    """`clvit review`'s server in its own process, on one port across restarts."""

    def __init__(self, project: Path):
        self.project, self.port, self.process, self.up = project, 0, None, threading.Event()
        self.log = project.parent / "server.log"

    def start(self) -> None:
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
        with open(self.log, "a") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-c", SERVE, str(self.project), str(self.port)],
                stdout=subprocess.PIPE,
                stderr=log,
                text=True,
                env=env,
            )
        self.port = int(self.process.stdout.readline())
        self.up.set()

    def stop(self, sig: int) -> None:
        self.up.clear()
        self.process.send_signal(sig)
        self.process.wait(timeout=20)


class Client(threading.Thread):
    def __init__(self, server: Server, frame_ids: list[int], seed: int, ops: list, inflight: list):
        super().__init__(daemon=True)
        self.server, self.rng = server, random.Random(seed)
        self.active = list(frame_ids)  # frames whose every outcome is known so far
        self.stack: dict[int, list] = {f: [] for f in frame_ids}  # its not-undone decisions, as answered
        self.answered: list[tuple] = []  # (frame, action, at) that got a 200
        self.undone: list[tuple] = []  # the decisions undone by a 200
        self.unknown: dict[int, int] = {}  # frame -> requests without an answer
        self.failures: list[str] = []
        self.ops, self.inflight = ops, inflight

    def post(self, path: str, body: dict):
        self.server.up.wait(30)
        connection = http.client.HTTPConnection("127.0.0.1", self.server.port, timeout=30)
        self.inflight.append(1)
        try:
            connection.request("POST", path, json.dumps(body), {"Content-Type": "application/json", CSRF_HEADER: "1"})
            response = connection.getresponse()
            return response.status, json.loads(response.read() or b"null")
        finally:
            self.inflight.pop()
            connection.close()

    def run(self) -> None:
        for _ in range(OPS_PER_CLIENT):
            if not self.active:
                return
            frame = self.rng.choice(self.active)
            stack = self.stack[frame]
            roll = self.rng.random()
            if stack and roll < 0.3:
                path, body, action = "/api/undo", {"frame_id": frame}, "undo"
            elif roll < 0.4:
                x = self.rng.uniform(2, W - 2)
                shapes = [{"type": "polyline", "points": [[x, 1], [x, H - 1]], "width_px": 3}]
                path, body, action = f"/api/frames/{frame}/label", {"shapes": shapes, "base": "empty"}, "hand_label"
            else:
                action = self.rng.choice(["accept", "reject"])
                path, body = f"/api/frames/{frame}/decision", {"action": action}
            try:
                status, answer = self.post(path, body)
            except ConnectionRefusedError:  # never reached a server: nothing was done
                continue
            except (OSError, http.client.HTTPException):  # the server died with the request
                self.unknown[frame] = self.unknown.get(frame, 0) + 1
                self.active.remove(frame)
                continue
            finally:
                self.ops.append(1)
            if status != 200:
                self.failures.append(f"{path} {body}: {status} {answer}")
            elif action == "undo":
                self.undone.append(stack.pop())
            else:
                f = answer["frame"]
                assert f["id"] == frame and f["status"] == STATUS_OF[action], answer
                stack.append((frame, action, f["decided_at"]))
                self.answered.append(stack[-1])


def _project(root: Path) -> Path:
    rng = np.random.default_rng(0)
    for k in range(CLIENTS * FRAMES_PER_CLIENT):
        write_image(root / "pool" / f"frame_{k:03d}.png", rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    with Project.create(root / "proj", root / "pool", site="soak") as project:
        for k, frame in enumerate(project.frames(order="name")):
            mask = np.zeros((H, W), np.uint8)
            mask[:, k % W] = 1
            project.record_prediction(frame.id, 1, "m.safetensors", mask, 0.5)
    return root / "proj"


@pytest.mark.timeout(120)
def test_review_app_survives_concurrent_clients_a_restart_and_a_kill(tmp_path):
    project_path = _project(tmp_path)
    with Project.open(project_path) as project:
        ids = [f.id for f in project.frames(order="name")]
    server = Server(project_path)
    server.start()
    ops, inflight = [], []
    clients = [Client(server, ids[k::CLIENTS], seed=k, ops=ops, inflight=inflight) for k in range(CLIENTS)]
    total = CLIENTS * OPS_PER_CLIENT
    try:
        for client in clients:
            client.start()
        while len(ops) < total // 3 and any(c.is_alive() for c in clients):
            time.sleep(0.01)
        server.stop(signal.SIGINT)  # a clean restart
        server.start()
        while len(ops) < 2 * total // 3 and any(c.is_alive() for c in clients):
            time.sleep(0.001)
        while len(inflight) < 2 and any(c.is_alive() for c in clients):
            time.sleep(0.0005)  # kill it while requests are being served
        server.stop(signal.SIGKILL)
        server.start()
        for client in clients:
            client.join(90)
    finally:
        server.stop(signal.SIGINT)

    assert not [f for c in clients for f in c.failures], [f for c in clients for f in c.failures][:5]
    answered = sum(len(c.answered) + len(c.undone) for c in clients)
    assert answered > total // 2, f"only {answered} of {total} requests answered"
    assert "Traceback" not in server.log.read_text()

    db = sqlite3.connect(project_path / "project.db")
    assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
    rows = db.execute("SELECT frame_id, action, at, undone_at IS NOT NULL FROM decisions ORDER BY id").fetchall()
    status = dict(db.execute("SELECT id, status FROM frames").fetchall())
    labels = db.execute("SELECT label FROM frames WHERE label IS NOT NULL").fetchall()
    db.close()

    # A decision is known by (frame, action, at); two in one millisecond count as two of one key.
    for c in clients:
        for frame in c.stack:
            logged = Counter((f, a, at) for f, a, at, _ in rows if f == frame)
            logged_undone = Counter((f, a, at) for f, a, at, undone in rows if f == frame and undone)
            answered = Counter(d for d in c.answered if d[0] == frame)
            answered_undone = Counter(d for d in c.undone if d[0] == frame)
            unanswered = c.unknown.get(frame, 0)
            for decision, n in answered.items():
                assert logged[decision] >= n, f"{decision}: answered 200 but not in the log"
            # Only a request that got no answer may have left a row nobody was told about.
            assert sum((logged - answered).values()) <= unanswered, (frame, logged - answered)
            assert not answered_undone - logged_undone, f"answered as undone but not: {answered_undone - logged_undone}"
            live = [(f, a, at) for f, a, at, undone in rows if f == frame and not undone]
            assert status[frame] == (STATUS_OF[live[-1][1]] if live else "predicted"), (frame, status[frame], live)
            if not unanswered:  # every outcome known: the log is exactly what the client was told
                assert logged == answered and logged_undone == answered_undone, frame
                assert live == c.stack[frame]
    assert all((project_path / label).is_file() for (label,) in labels)
