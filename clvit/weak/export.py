"""The labelled frames of a project as a dataset (`clvit weak export`), for `clvit train`.

export_dataset(Project.open("proj"), "data/")   # data/<site>/images, masks, labels.jsonl
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..errors import ClvitError
from ..io import read_mask, write_bytes, write_image, write_text
from .project import Frame, Project


def export_dataset(project: Project, out: str | os.PathLike) -> dict:
    """Write the labelled frames as OUT/<site>/images, masks and labels.jsonl.

    labels.jsonl has one JSON object per frame: name, image, mask (relative to OUT/<site>),
    origin ("weak" | "hand" | "import"), phase, source (the checkpoint that predicted a weak
    label, or the hand label's tool: polyline, brush, oracle, cvat, coco, labelme), decided_by,
    decided_at, score. Re-exporting to the same folder replaces the previous export.
    """
    site_dir = Path(out) / project.config["site"]
    index_path = site_dir / "labels.jsonl"
    if site_dir.exists() and any(site_dir.iterdir()) and not index_path.is_file():
        raise ClvitError(
            f"{site_dir}: exists and is not a previous 'weak export' (no labels.jsonl); choose another OUT"
        )
    previous = set()
    if index_path.is_file():
        for line in index_path.read_text().splitlines():
            if line.strip():
                entry = json.loads(line)
                previous |= {entry["image"], entry["mask"]}
    records = []
    for frame, mask_path, _origin in project.labelled_frames():
        image_src = project.image_path(frame)
        image_rel = f"images/{image_src.name}"
        mask_rel = f"masks/{frame.name}.png"
        _copy_atomic(image_src, site_dir / image_rel)
        write_image(site_dir / mask_rel, read_mask(mask_path) * 255)
        records.append(_label_record(project, frame, image_rel, mask_rel))
    write_text(index_path, "".join(json.dumps(r) + "\n" for r in records))
    for stale in previous - {r["image"] for r in records} - {r["mask"] for r in records}:
        (site_dir / stale).unlink(missing_ok=True)  # a label undone since the last export
    weak = sum(r["origin"] == "weak" for r in records)
    return {
        "site_dir": str(site_dir),
        "frames": len(records),
        "weak": weak,
        "hand": len(records) - weak,
        "unlabelled": project.status_counts()["total"] - len(records),
    }


IMPORT_SOURCES = ("cvat", "coco", "labelme", "import")


def _label_record(project: Project, frame: Frame, image_rel: str, mask_rel: str) -> dict:
    if frame.status == "accepted":
        pred = project.prediction(frame, frame.phase)
        origin, source = "weak", pred.model
    else:
        origin = "import" if frame.label_source in IMPORT_SOURCES else "hand"
        source = frame.label_source
    return {
        "name": frame.name,
        "image": image_rel,
        "mask": mask_rel,
        "origin": origin,
        "phase": frame.phase,
        "source": source,
        "decided_by": frame.decided_by,
        "decided_at": frame.decided_at,
        "score": frame.score,
    }


def _copy_atomic(src: Path, dst: Path) -> None:
    if dst.exists() and dst.stat().st_size == src.stat().st_size:
        return
    write_bytes(dst, src.read_bytes())
