"""The labelling project: a folder of frames from a new cave and its state in SQLite.

A project adapts a detector to a new site with very few hand labels (paper Sec. III-C.4):
after each training phase the phase's model predicts every frame not yet labelled; an expert
(a person in `clvit review`, or the simulated expert of `clvit weak sort`) accepts the good
predictions as *weak labels* and rejects the rest; a share of the rejected frames is labelled
by hand; all of it joins the training set of the next phase.

Layout of a project folder ``PROJ`` (every path stored in the database is relative to PROJ)::

    PROJ/project.db                 SQLite state (WAL mode), the only source of truth
    PROJ/frames/<name>.<ext>        the pool's frames (copied, or extracted from a video)
    PROJ/predictions/phase<k>/<name>.png   phase k's predicted mask per frame ({0,255} PNG)
    PROJ/labels/<name>.<n>.png      hand labels (a new file per save, so undo can go back)
    PROJ/models/phase<k>/           phase k's training run (best/last.safetensors, metrics)

Python API (the review app and the format imports build on it; keep it stable)::

    from clvit.weak.project import Project
    project = Project.create("proj", pool="frames_dir_or_video.mp4", every=1,
                             seed_data="data", seed_sites=["florida", "spain"],
                             model="clvit-light", size=(320, 180))
    project = Project.open("proj")
    for frame in project.frames(status="predicted", order="score_desc"):
        project.image_path(frame)             # absolute Path of the frame's image
        project.prediction_mask_path(frame)   # Path of its latest predicted mask, or None
        project.decide(frame.id, "accept", by="alice")   # or "reject"
    project.undo(by="alice")                  # undo alice's last decision (any frame)
    project.undo(by="alice", frame_id=7)      # undo the last decision on frame 7
    project.save_hand_label(frame.id, mask_uint8, by="alice", source="polyline",
                            geometry={"points": [[x, y], ...], "width_px": 6})
    project.status_counts()   # {"unlabelled": .., "predicted": .., "accepted": .., "rejected": ..,
                              #  "hand_labelled": .., "total": ..}
    project.phase_summary()   # per phase: accepted, rejected, hand-labelled, remaining, shares

Frame status (``Frame.status``):
    unlabelled     no prediction yet
    predicted      a prediction of phase ``Frame.phase`` awaits a decision
    accepted       that prediction was accepted: it is the frame's (weak) label
    rejected       that prediction was rejected; the frame waits for a hand label or for the
                   next phase's prediction
    hand_labelled  labelled by hand (drawn, or imported from CVAT/COCO/LabelMe) in phase ``phase``
                   (the latest phase trained or predicted when it was saved; 0 before any)

``Frame.phase`` is the phase of the prediction the status refers to (for hand labels: the
phase work was in when it was saved). ``Frame.score`` is the confidence of the latest
prediction in [0, 1] (higher = more likely right; see clvit.weak.confidence.prediction_score).

Safety: every write is one ``BEGIN IMMEDIATE`` transaction with a busy timeout, so several
processes, threads and browser tabs can write at once without corrupting the state; a file a
row points to (mask, label) is written to a temporary file and renamed *before* the row is
committed, so killing any command at any moment loses nothing. One ``Project`` object may be
shared between threads (an internal lock serialises its connection).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from ..errors import ClvitError, quote_path
from ..io import list_images, write_bytes, write_image

DB_NAME = "project.db"
SCHEMA_VERSION = 1
STATUSES = ("unlabelled", "predicted", "accepted", "rejected", "hand_labelled")
HAND_LABEL_SOURCES = ("polyline", "brush", "cvat", "coco", "labelme", "oracle", "import")
ORDERS = ("score_desc", "score_asc", "name")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".webm")
BUSY_TIMEOUT_MS = 60_000

_SCHEMA = """
CREATE TABLE meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL                 -- JSON
);
CREATE TABLE frames (
    id            INTEGER PRIMARY KEY,
    name          TEXT NOT NULL UNIQUE, -- file stem, unique in the project
    image         TEXT NOT NULL,        -- path relative to the project
    status        TEXT NOT NULL DEFAULT 'unlabelled'
                  CHECK (status IN ('unlabelled','predicted','accepted','rejected','hand_labelled')),
    phase         INTEGER,              -- phase the status refers to
    decided_by    TEXT,                 -- who or what set the status (expert name, 'auto:...')
    decided_at    TEXT,                 -- ISO 8601 UTC
    score         REAL,                 -- confidence of the latest prediction
    label         TEXT,                 -- hand-label mask path (relative), if any
    label_source  TEXT,                 -- polyline|brush|cvat|coco|labelme|oracle|import
    label_geometry TEXT                 -- JSON the drawing tool or importer gave, if any
);
CREATE TABLE predictions (
    id         INTEGER PRIMARY KEY,
    frame_id   INTEGER NOT NULL REFERENCES frames(id),
    phase      INTEGER NOT NULL,
    model      TEXT NOT NULL,           -- checkpoint path (relative if inside the project)
    mask       TEXT NOT NULL,           -- mask path relative to the project
    score      REAL NOT NULL,
    line       TEXT,                    -- JSON: the dominant line, or null
    created_at TEXT NOT NULL,
    UNIQUE (frame_id, phase)
);
CREATE TABLE decisions (
    id        INTEGER PRIMARY KEY,
    frame_id  INTEGER NOT NULL REFERENCES frames(id),
    action    TEXT NOT NULL CHECK (action IN ('accept','reject','hand_label')),
    phase     INTEGER,
    by        TEXT NOT NULL,
    at        TEXT NOT NULL,
    detail    TEXT,                     -- JSON (oracle IoU, label source, ...)
    previous  TEXT NOT NULL,            -- JSON of the frame's columns before, for undo
    undone_by TEXT,
    undone_at TEXT
);
CREATE INDEX decisions_frame ON decisions (frame_id, id);
CREATE TABLE phases (
    phase      INTEGER PRIMARY KEY,
    checkpoint TEXT NOT NULL,           -- best checkpoint, relative to the project
    trained_at TEXT NOT NULL,
    info       TEXT NOT NULL            -- JSON: sample counts, history, validation metrics
);
"""

# The frame columns a decision may change; saved before each decision so undo restores them.
_UNDOABLE = ("status", "phase", "decided_by", "decided_at", "label", "label_source", "label_geometry")


@dataclasses.dataclass(frozen=True)
class Frame:
    id: int
    name: str
    image: str  # relative to the project root
    status: str
    phase: int | None
    decided_by: str | None
    decided_at: str | None
    score: float | None
    label: str | None  # hand-label mask, relative to the project root
    label_source: str | None
    label_geometry: dict | list | None


@dataclasses.dataclass(frozen=True)
class Prediction:
    frame_id: int
    phase: int
    model: str
    mask: str  # relative to the project root
    score: float
    line: dict | None
    created_at: str


@dataclasses.dataclass(frozen=True)
class Decision:
    id: int
    frame_id: int
    action: str  # accept | reject | hand_label
    phase: int | None
    by: str
    at: str
    detail: dict | None
    undone_by: str | None
    undone_at: str | None


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


class Project:
    """A labelling project on disk. Use `Project.create` or `Project.open`, not the constructor."""

    def __init__(self, root: Path, connection: sqlite3.Connection):
        self.root = root
        self._db = connection
        self._lock = threading.RLock()

    # ---------------------------------------------------------------- create / open
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        pool: str | os.PathLike,
        *,
        every: int = 1,
        seed_data: str | os.PathLike | None = None,
        seed_sites: Iterable[str] = (),
        model: str | None = None,
        size: tuple[int, int] | None = None,
        site: str | None = None,
        weak_weight: float = 0.5,
        model_kwargs: dict | None = None,
        start_weights: str | os.PathLike | None = None,
        progress: bool = False,
    ) -> Project:
        """Create a project in folder `path` over `pool` (a folder of images or a video file).

        Frames are copied (or extracted from the video, every `every`-th frame) into
        PROJ/frames/. `seed_data`/`seed_sites` name the labelled dataset phase 1 trains on;
        `model` and `size` (width, height in px) are the detector and its input size (default
        clvit-light at 320x180, or the start checkpoint's);
        `site` names the new site in exports (default: the pool folder's name);
        `weak_weight` is the loss weight of accepted weak labels (hand labels weigh 1.0);
        `model_kwargs` go to create_model (e.g. a smaller decoder).
        `start_weights` (a clvit checkpoint, e.g. clvit.shipped.SHIPPED_WEIGHTS) becomes phase 1's
        model: it is copied into the project, `clvit weak predict` runs at once, and phase 2 trains
        from it on the labels the expert gives.
        Re-running after a killed `create` carries on: copied frames are kept.
        """
        root = Path(path)
        pool = Path(pool)
        if (root / DB_NAME).exists():
            raise ClvitError(f"{root}: already a labelling project (remove it or use another folder)")
        if every < 1:
            raise ClvitError(f"--every {every}: must be at least 1")
        if not 0.0 <= weak_weight <= 10.0:
            raise ClvitError(f"weak weight {weak_weight}: expected a number in [0, 10]")
        seed_sites = [s for s in seed_sites if s]
        if seed_sites and seed_data is None:
            raise ClvitError("--seed-sites needs --seed-data ROOT")
        if seed_data is not None:
            seed_data = Path(seed_data).resolve()
            for s in seed_sites:
                if not (seed_data / s / "images").is_dir():
                    raise ClvitError(f"{seed_data / s}: seed site has no images/ folder")
        if not pool.exists():
            raise ClvitError(f"{pool}: no such folder or video")
        start = None
        if start_weights is not None:
            from ..checkpoint import read_meta

            start, start_meta = Path(start_weights), read_meta(start_weights)
            if model is not None and model != start_meta.model:
                raise ClvitError(f"{start}: checkpoint is of model {start_meta.model!r}, not --model {model!r}")
            model, model_kwargs = start_meta.model, dict(start_meta.model_kwargs)
            size = size or (start_meta.width, start_meta.height)
        model, size = model or "clvit-light", size or (320, 180)
        frames_dir = root / "frames"
        frames_dir.mkdir(parents=True, exist_ok=True)
        if pool.is_dir():
            images = _copy_pool_folder(pool, frames_dir, every, progress)
        elif pool.suffix.lower() in VIDEO_SUFFIXES:
            images = _extract_video(pool, frames_dir, every, progress)
        else:
            raise ClvitError(f"{pool}: expected a folder of images or a video ({', '.join(VIDEO_SUFFIXES)})")
        if not images:
            raise ClvitError(f"{pool}: no frames found")
        if site is None:
            site = pool.parent.name if pool.is_dir() and pool.name == "images" else pool.stem
        config = {
            "schema": SCHEMA_VERSION,
            "created_at": utc_now(),
            "pool": str(pool.resolve()),
            "every": every,
            "site": site,
            "seed_data": str(seed_data) if seed_data else None,
            "seed_sites": seed_sites,
            "model": model,
            "width": int(size[0]),
            "height": int(size[1]),
            "weak_weight": float(weak_weight),
            "model_kwargs": dict(model_kwargs or {}),
            "start_weights": str(start.resolve()) if start else None,
        }
        phase1 = None
        if start is not None:  # phase 1's model is the start checkpoint, copied in (atomically)
            phase1 = root / "models" / "phase1" / "start.safetensors"
            write_bytes(phase1, start.read_bytes())
        # The database appears under its final name only once complete: a killed create
        # leaves no half-made project, and a re-run finds the copied frames in place.
        tmp = root / f".{DB_NAME}.tmp"
        tmp.unlink(missing_ok=True)
        db = sqlite3.connect(tmp, isolation_level=None)
        try:
            db.executescript(_SCHEMA)
            db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            db.execute("BEGIN")
            db.executemany(
                "INSERT INTO meta (key, value) VALUES (?, ?)", [(k, json.dumps(v)) for k, v in config.items()]
            )
            db.executemany(
                "INSERT INTO frames (name, image) VALUES (?, ?)",
                [(p.stem, p.relative_to(root).as_posix()) for p in images],
            )
            if phase1 is not None:
                info = {"phase": 1, "start_weights": config["start_weights"], "samples": 0}
                db.execute(
                    "INSERT INTO phases (phase, checkpoint, trained_at, info) VALUES (1, ?, ?, ?)",
                    (phase1.relative_to(root).as_posix(), config["created_at"], json.dumps(info)),
                )
            db.execute("COMMIT")
        finally:
            db.close()
        os.replace(tmp, root / DB_NAME)
        return cls.open(root)

    @classmethod
    def open(cls, path: str | os.PathLike) -> Project:
        """Open an existing project folder (raises ClvitError if it is not one)."""
        root = Path(path)
        db_path = root / DB_NAME
        if not db_path.is_file():
            raise ClvitError(f"{root}: not a labelling project (no {DB_NAME}; create one with 'clvit weak init')")
        db = sqlite3.connect(db_path, isolation_level=None, check_same_thread=False, timeout=BUSY_TIMEOUT_MS / 1000)
        db.row_factory = sqlite3.Row
        try:
            db.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
            db.execute("PRAGMA journal_mode = WAL")
            db.execute("PRAGMA synchronous = NORMAL")  # WAL + NORMAL: durable across process kills
            db.execute("PRAGMA foreign_keys = ON")
            version = db.execute("PRAGMA user_version").fetchone()[0]
            problem = db.execute("PRAGMA quick_check").fetchone()[0]  # damaged pages, found now, not mid-session
            if problem != "ok":
                raise sqlite3.DatabaseError(problem)
        except sqlite3.DatabaseError as e:
            db.close()
            raise ClvitError(
                f"{quote_path(db_path)}: damaged project database ({e}); restore it from a backup"
            ) from None
        if version != SCHEMA_VERSION:
            db.close()
            raise ClvitError(f"{db_path}: project schema version {version}, this clvit reads {SCHEMA_VERSION}")
        return cls(root.resolve(), db)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> Project:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction (BEGIN IMMEDIATE: takes the write lock up front, so two
        writers queue on the busy timeout instead of failing half-way)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _query(self, sql: str, params: tuple | list = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._db.execute(sql, params).fetchall()

    # ---------------------------------------------------------------- configuration
    @property
    def config(self) -> dict:
        """The project settings: site, seed_data, seed_sites, model, width, height, weak_weight, ..."""
        return {row["key"]: json.loads(row["value"]) for row in self._query("SELECT key, value FROM meta")}

    def set_config(self, **values) -> None:
        with self.transaction() as db:
            db.executemany(
                "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                [(k, json.dumps(v)) for k, v in values.items()],
            )

    @property
    def size(self) -> tuple[int, int]:
        """Model input size (width, height) in px."""
        c = self.config
        return int(c["width"]), int(c["height"])

    # ---------------------------------------------------------------- paths
    def path(self, relpath: str) -> Path:
        """Absolute path of a project-relative path; refuses anything that leaves the project."""
        p = (self.root / relpath).resolve()
        if not p.is_relative_to(self.root):
            raise ClvitError(f"{relpath}: path leaves the project folder")
        return p

    def image_path(self, frame: Frame | int) -> Path:
        return self.path(self._frame(frame).image)

    def prediction_mask_path(self, frame: Frame | int, phase: int | None = None) -> Path | None:
        """Mask of the frame's prediction in `phase` (default: its latest), or None."""
        pred = self.prediction(frame, phase)
        return self.path(pred.mask) if pred else None

    def label_mask_path(self, frame: Frame | int) -> Path | None:
        """Mask of the frame's label: the hand label, or the accepted prediction; else None.
        (Reads the frame's current state, so a stale Frame object is fine.)"""
        frame = self.frame(_frame_id(frame))
        if frame.status == "hand_labelled":
            return self.path(frame.label)
        if frame.status == "accepted":
            return self.prediction_mask_path(frame, frame.phase)
        return None

    def model_dir(self, phase: int) -> Path:
        return self.root / "models" / f"phase{phase}"

    # ---------------------------------------------------------------- frames
    def frames(
        self,
        status: str | Iterable[str] | None = None,
        order: str = "name",
        phase: int | None = None,
        limit: int | None = None,
    ) -> list[Frame]:
        """Frames, optionally only those with `status` (one or several) and `phase`.

        order: "name", "score_desc" (most confident first) or "score_asc"; frames without a
        score sort last either way.
        """
        if order not in ORDERS:
            raise ClvitError(f"order {order!r}: expected one of {', '.join(ORDERS)}")
        where, params = [], []
        if status is not None:
            statuses = [status] if isinstance(status, str) else list(status)
            for s in statuses:
                if s not in STATUSES:
                    raise ClvitError(f"status {s!r}: expected one of {', '.join(STATUSES)}")
            where.append(f"status IN ({','.join('?' * len(statuses))})")
            params += statuses
        if phase is not None:
            where.append("phase = ?")
            params.append(phase)
        sql = "SELECT * FROM frames"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += {
            "name": " ORDER BY name",
            "score_desc": " ORDER BY score IS NULL, score DESC, name",
            "score_asc": " ORDER BY score IS NULL, score ASC, name",
        }[order]
        if limit is not None:
            sql += f" LIMIT {int(limit)}"
        return [_frame_from_row(r) for r in self._query(sql, params)]

    def frame(self, key: int | str) -> Frame:
        """One frame by id (int) or name (str)."""
        column = "id" if isinstance(key, (int, np.integer)) else "name"
        rows = self._query(f"SELECT * FROM frames WHERE {column} = ?", (int(key) if column == "id" else key,))
        if not rows:
            raise ClvitError(f"{self.root}: no frame {key!r}")
        return _frame_from_row(rows[0])

    def _frame(self, frame: Frame | int | str) -> Frame:
        return frame if isinstance(frame, Frame) else self.frame(frame)

    def status_counts(self) -> dict[str, int]:
        """Number of frames per status (every status present, zeros included) and "total"."""
        counts = dict.fromkeys(STATUSES, 0)
        for row in self._query("SELECT status, COUNT(*) AS n FROM frames GROUP BY status"):
            counts[row["status"]] = row["n"]
        counts["total"] = sum(counts[s] for s in STATUSES)
        return counts

    # ---------------------------------------------------------------- predictions
    def record_prediction(
        self, frame: Frame | int, phase: int, model: str, mask: np.ndarray, score: float, line: dict | None = None
    ) -> Frame:
        """Store phase `phase`'s predicted mask (uint8 HxW, non-zero = caveline) for a frame.

        The mask file is written first, then the row; a frame already accepted or labelled by
        hand keeps its status (its prediction is still kept for comparison).
        """
        frame = self._frame(frame)
        rel = f"predictions/phase{phase}/{frame.name}.png"
        write_image(self.root / rel, (np.asarray(mask) > 0).astype(np.uint8) * 255)
        now = utc_now()
        with self.transaction() as db:
            db.execute(
                "INSERT OR REPLACE INTO predictions (frame_id, phase, model, mask, score, line, created_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (frame.id, phase, model, rel, float(score), json.dumps(line), now),
            )
            db.execute("UPDATE frames SET score = ? WHERE id = ?", (float(score), frame.id))
            db.execute(
                "UPDATE frames SET status = 'predicted', phase = ?, decided_by = NULL, decided_at = NULL "
                "WHERE id = ? AND status IN ('unlabelled', 'predicted', 'rejected')",
                (phase, frame.id),
            )
        return self.frame(frame.id)

    def prediction(self, frame: Frame | int, phase: int | None = None) -> Prediction | None:
        """The frame's prediction in `phase` (default: the latest phase that predicted it)."""
        frame_id = self._frame(frame).id
        if phase is None:
            rows = self._query("SELECT * FROM predictions WHERE frame_id = ? ORDER BY phase DESC LIMIT 1", (frame_id,))
        else:
            rows = self._query("SELECT * FROM predictions WHERE frame_id = ? AND phase = ?", (frame_id, phase))
        return _prediction_from_row(rows[0]) if rows else None

    def predictions(self, phase: int | None = None) -> list[Prediction]:
        sql, params = "SELECT * FROM predictions", ()
        if phase is not None:
            sql, params = sql + " WHERE phase = ?", (phase,)
        return [_prediction_from_row(r) for r in self._query(sql + " ORDER BY frame_id, phase", params)]

    def predicted_frame_ids(self, phase: int) -> set[int]:
        return {r[0] for r in self._query("SELECT frame_id FROM predictions WHERE phase = ?", (phase,))}

    # ---------------------------------------------------------------- decisions
    def decide(self, frame: Frame | int, action: str, by: str, detail: dict | None = None) -> Frame:
        """Accept or reject the frame's latest prediction (action "accept" or "reject").

        Allowed whenever the frame has a prediction, so an expert can change their mind;
        the decision is logged and can be undone. Returns the updated frame.
        """
        if action not in ("accept", "reject"):
            raise ClvitError(f"decision {action!r}: expected 'accept' or 'reject'")
        if not by:
            raise ClvitError("a decision needs the name of who made it (by=...)")
        status = "accepted" if action == "accept" else "rejected"
        with self.transaction() as db:
            row = db.execute("SELECT * FROM frames WHERE id = ?", (_frame_id(frame),)).fetchone()
            if row is None:
                raise ClvitError(f"{self.root}: no frame {frame!r}")
            pred = db.execute(
                "SELECT phase FROM predictions WHERE frame_id = ? ORDER BY phase DESC LIMIT 1", (row["id"],)
            ).fetchone()
            if pred is None:
                raise ClvitError(f"frame {row['name']}: has no prediction to {action} (run 'clvit weak predict')")
            now = utc_now()
            self._log(db, row, action, pred["phase"], by, now, detail)
            db.execute(
                "UPDATE frames SET status = ?, phase = ?, decided_by = ?, decided_at = ? WHERE id = ?",
                (status, pred["phase"], by, now, row["id"]),
            )
        return self.frame(row["id"])

    def save_hand_label(
        self,
        frame: Frame | int,
        mask: np.ndarray,
        by: str,
        source: str = "polyline",
        geometry: dict | list | None = None,
    ) -> Frame:
        """Label a frame by hand: `mask` uint8 HxW (non-zero = caveline), in the frame's size.

        The mask goes to a new file PROJ/labels/<name>.<n>.png (atomic write), then the frame
        row becomes hand_labelled in one transaction. `geometry` (JSON-able) keeps what was
        drawn or imported, e.g. {"points": [[x, y], ...], "width_px": 6}, for re-editing.
        """
        if source not in HAND_LABEL_SOURCES:
            raise ClvitError(f"label source {source!r}: expected one of {', '.join(HAND_LABEL_SOURCES)}")
        if not by:
            raise ClvitError("a hand label needs the name of who made it (by=...)")
        frame = self._frame(frame)
        mask = np.asarray(mask)
        if mask.ndim != 2:
            raise ClvitError(f"frame {frame.name}: hand label must be a HxW mask, got shape {mask.shape}")
        rel = f"labels/{frame.name}.{time.time_ns()}.png"
        write_image(self.root / rel, (mask > 0).astype(np.uint8) * 255)
        geometry_json = json.dumps(geometry) if geometry is not None else None
        with self.transaction() as db:
            row = db.execute("SELECT * FROM frames WHERE id = ?", (frame.id,)).fetchone()
            phase = _working_phase(db)
            now = utc_now()
            self._log(db, row, "hand_label", phase, by, now, {"source": source, "label": rel})
            db.execute(
                "UPDATE frames SET status = 'hand_labelled', phase = ?, decided_by = ?, decided_at = ?, "
                "label = ?, label_source = ?, label_geometry = ? WHERE id = ?",
                (phase, by, now, rel, source, geometry_json, frame.id),
            )
        return self.frame(frame.id)

    def undo(self, by: str, frame_id: int | None = None) -> Frame | None:
        """Undo the last decision `by` made (or, with `frame_id`, the last one on that frame,
        whoever made it). Returns the restored frame, or None if there is nothing to undo."""
        with self.transaction() as db:
            if frame_id is None:
                d = db.execute(
                    "SELECT * FROM decisions WHERE by = ? AND undone_at IS NULL ORDER BY id DESC LIMIT 1", (by,)
                ).fetchone()
            else:
                d = db.execute(
                    "SELECT * FROM decisions WHERE frame_id = ? AND undone_at IS NULL ORDER BY id DESC LIMIT 1",
                    (int(frame_id),),
                ).fetchone()
            if d is None:
                return None
            later = db.execute(
                "SELECT by FROM decisions WHERE frame_id = ? AND id > ? AND undone_at IS NULL", (d["frame_id"], d["id"])
            ).fetchone()
            if later is not None:  # restoring d's "before" would silently drop the later change
                raise ClvitError(
                    f"frame {d['frame_id']}: changed by {later['by']} after {by}'s decision; undo that one first"
                )
            previous = json.loads(d["previous"])
            db.execute(
                f"UPDATE frames SET {', '.join(f'{c} = ?' for c in _UNDOABLE)} WHERE id = ?",
                [previous[c] for c in _UNDOABLE] + [d["frame_id"]],
            )
            db.execute("UPDATE decisions SET undone_by = ?, undone_at = ? WHERE id = ?", (by, utc_now(), d["id"]))
        return self.frame(d["frame_id"])

    def _log(self, db, row: sqlite3.Row, action: str, phase: int | None, by: str, now: str, detail) -> None:
        previous = {c: row[c] for c in _UNDOABLE}
        db.execute(
            "INSERT INTO decisions (frame_id, action, phase, by, at, detail, previous) VALUES (?, ?, ?, ?, ?, ?, ?)",
            (
                row["id"],
                action,
                phase,
                by,
                now,
                json.dumps(detail) if detail is not None else None,
                json.dumps(previous),
            ),
        )

    def decisions(self, frame_id: int | None = None, include_undone: bool = True) -> list[Decision]:
        """The decision log, oldest first."""
        where, params = [], []
        if frame_id is not None:
            where.append("frame_id = ?")
            params.append(int(frame_id))
        if not include_undone:
            where.append("undone_at IS NULL")
        sql = "SELECT * FROM decisions" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id"
        return [
            Decision(
                id=r["id"],
                frame_id=r["frame_id"],
                action=r["action"],
                phase=r["phase"],
                by=r["by"],
                at=r["at"],
                detail=json.loads(r["detail"]) if r["detail"] else None,
                undone_by=r["undone_by"],
                undone_at=r["undone_at"],
            )
            for r in self._query(sql, params)
        ]

    # ---------------------------------------------------------------- phases
    @property
    def current_phase(self) -> int:
        """The latest trained phase (0 before phase 1 is trained)."""
        return self._query("SELECT COALESCE(MAX(phase), 0) FROM phases")[0][0]

    def record_phase(self, phase: int, checkpoint: Path, info: dict) -> None:
        """Register phase `phase`'s trained model (after its checkpoint file is complete)."""
        checkpoint = Path(checkpoint).resolve()
        rel = checkpoint.relative_to(self.root).as_posix() if checkpoint.is_relative_to(self.root) else str(checkpoint)
        with self.transaction() as db:
            db.execute(
                "INSERT OR REPLACE INTO phases (phase, checkpoint, trained_at, info) VALUES (?, ?, ?, ?)",
                (phase, rel, utc_now(), json.dumps(info)),
            )

    def phases(self) -> list[dict]:
        """Trained phases: [{"phase", "checkpoint" (absolute path), "trained_at", "info"}]."""
        return [
            {
                "phase": r["phase"],
                "checkpoint": str(self.root / r["checkpoint"]),
                "trained_at": r["trained_at"],
                "info": json.loads(r["info"]),
            }
            for r in self._query("SELECT * FROM phases ORDER BY phase")
        ]

    def checkpoint(self, phase: int | None = None) -> Path:
        """Phase `phase`'s model (default: the current phase's)."""
        phase = self.current_phase if phase is None else phase
        rows = self._query("SELECT checkpoint FROM phases WHERE phase = ?", (phase,))
        if not rows:
            raise ClvitError(f"{self.root}: phase {phase} has no trained model (run 'clvit weak train')")
        return self.root / rows[0][0]

    # ---------------------------------------------------------------- summaries
    def phase_summary(self) -> list[dict]:
        """Per phase k (1..): what happened to phase k's predictions, and where the project stood after it.

        predicted      frames phase k's model predicted
        accepted       frames whose label is phase k's accepted prediction (weak labels)
        rejected       frames whose final verdict on phase k's prediction was reject
        hand_labelled  frames labelled by hand during phase k
        decided_by_expert / decided_automatically   accept/reject verdicts by a person (or the
                       simulated expert) vs. by the confidence rule ('auto:...')
        good_share     accepted / all frames (the paper's "share of good predictions")
        labelled, remaining   frames labelled / not yet labelled after phase k (cumulative)
        hand_share     hand labels so far / frames labelled so far
        """
        total = self.status_counts()["total"]
        frames = self.frames()
        max_phase = max([self.current_phase] + [p.phase for p in self.predictions()] + [f.phase or 0 for f in frames])
        # The verdict that counts per (frame, phase) is the last one not undone.
        verdicts: dict[tuple[int, int], Decision] = {}
        for d in self.decisions(include_undone=False):
            if d.action in ("accept", "reject") and d.phase is not None:
                verdicts[(d.frame_id, d.phase)] = d
        predicted_counts = {r[0]: r[1] for r in self._query("SELECT phase, COUNT(*) FROM predictions GROUP BY phase")}
        summary, labelled, hand = [], 0, 0
        for k in range(1, max_phase + 1):
            ks = [v for (fid, p), v in verdicts.items() if p == k]
            accepted = sum(f.status == "accepted" and f.phase == k for f in frames)
            hand_k = sum(f.status == "hand_labelled" and f.phase == k for f in frames)
            labelled += accepted + hand_k
            hand += hand_k
            summary.append(
                {
                    "phase": k,
                    "predicted": predicted_counts.get(k, 0),
                    "accepted": accepted,
                    "rejected": sum(v.action == "reject" for v in ks),
                    "hand_labelled": hand_k,
                    "decided_by_expert": sum(not v.by.startswith("auto") for v in ks),
                    "decided_automatically": sum(v.by.startswith("auto") for v in ks),
                    "good_share": accepted / total if total else 0.0,
                    "labelled": labelled,
                    "remaining": total - labelled,
                    "hand_share": hand / labelled if labelled else 0.0,
                }
            )
        # Hand labels drawn before phase 1 was trained (phase 0) count into phase 1's numbers.
        early = sum(f.status == "hand_labelled" and f.phase == 0 for f in frames)
        if early and summary:
            for s in summary:
                s["labelled"] += early
                s["remaining"] -= early
            summary[0]["hand_labelled"] += early
            hand_so_far = 0
            for s in summary:
                hand_so_far += s["hand_labelled"]
                s["hand_share"] = hand_so_far / s["labelled"] if s["labelled"] else 0.0
        return summary

    def labelled_frames(self) -> list[tuple[Frame, Path, str]]:
        """(frame, label mask path, origin) for every labelled frame; origin is "weak:phase<k>"
        for an accepted prediction or "hand:<source>" for a hand label."""
        out = []
        for f in self.frames(status=("accepted", "hand_labelled")):
            origin = f"weak:phase{f.phase}" if f.status == "accepted" else f"hand:{f.label_source}"
            out.append((f, self.label_mask_path(f), origin))
        return out


# -------------------------------------------------------------------- helpers
def _working_phase(db) -> int:
    """The phase work is in: the latest trained or predicted phase (0 before any)."""
    return db.execute(
        "SELECT MAX(COALESCE((SELECT MAX(phase) FROM phases), 0), COALESCE((SELECT MAX(phase) FROM predictions), 0))"
    ).fetchone()[0]


def _frame_id(frame: Frame | int) -> int:
    return frame.id if isinstance(frame, Frame) else int(frame)


def _frame_from_row(row: sqlite3.Row) -> Frame:
    return Frame(
        id=row["id"],
        name=row["name"],
        image=row["image"],
        status=row["status"],
        phase=row["phase"],
        decided_by=row["decided_by"],
        decided_at=row["decided_at"],
        score=row["score"],
        label=row["label"],
        label_source=row["label_source"],
        label_geometry=json.loads(row["label_geometry"]) if row["label_geometry"] else None,
    )


def _prediction_from_row(row: sqlite3.Row) -> Prediction:
    return Prediction(
        frame_id=row["frame_id"],
        phase=row["phase"],
        model=row["model"],
        mask=row["mask"],
        score=row["score"],
        line=json.loads(row["line"]) if row["line"] else None,
        created_at=row["created_at"],
    )


def _copy_pool_folder(pool: Path, frames_dir: Path, every: int, progress: bool) -> list[Path]:
    from ..progress import progress_bar

    sources = list_images(pool)[::every]
    stems: dict[str, Path] = {}
    for src in sources:
        if src.stem in stems:
            raise ClvitError(f"{pool}: two frames named {src.stem!r} ({stems[src.stem].name}, {src.name})")
        stems[src.stem] = src
    out = []
    for src in progress_bar(sources, desc="copy frames", unit="frame", enabled=progress):
        dst = frames_dir / (src.stem + src.suffix.lower())
        if not (dst.exists() and dst.stat().st_size == src.stat().st_size):
            tmp = dst.with_name(f".{dst.name}.tmp")
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
        out.append(dst)
    return out


def _extract_video(video: Path, frames_dir: Path, every: int, progress: bool) -> list[Path]:
    import cv2

    from ..progress import progress_bar

    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        raise ClvitError(f"{video}: not a readable video")
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    out, index = [], 0
    with progress_bar(total=count or None, desc="extract frames", unit="frame", enabled=progress) as bar:
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            if index % every == 0:
                dst = frames_dir / f"{video.stem}_{index:06d}.png"
                if not dst.exists():
                    write_image(dst, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                out.append(dst)
            index += 1
            bar.update(1)
    capture.release()
    return out


__all__ = ["Project", "Frame", "Prediction", "Decision", "STATUSES", "HAND_LABEL_SOURCES", "ORDERS", "utc_now"]
