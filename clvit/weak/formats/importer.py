"""Annotation files into a project: read any of the formats, match images to frames, save.

    import_hand_labels(project, "annotations.xml", "cvat", by="alice")   # what `clvit weak import` runs
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from ...errors import ClvitError
from ...io import read_image
from .coco import read_coco_json
from .cvat import read_cvat_xml
from .labelme import read_labelme_json
from .labels import ImageLabel, ImportReport
from .shapes import DEFAULT_LINE_WIDTH_PX, MAX_LINE_WIDTH_PX

FORMATS = ("cvat", "coco", "labelme")


def read_labels(path: str | os.PathLike, fmt: str, width_px: float = DEFAULT_LINE_WIDTH_PX,
                labels: Iterable[str] | None = None, report: ImportReport | None = None) -> list[ImageLabel]:
    """Read an annotation file (or, for LabelMe, a folder of them) in format `fmt`.

    `width_px` is the drawn width of polylines that do not carry their own; `labels` keeps
    only shapes with these annotation labels (default: all). Images without any kept shape
    are left out: in CVAT and COCO an image without shapes usually means "not annotated".
    """
    if fmt not in FORMATS:
        raise ClvitError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if not 0.5 <= width_px <= MAX_LINE_WIDTH_PX:
        raise ClvitError(f"--width-px {width_px:g}: expected a number in [0.5, {MAX_LINE_WIDTH_PX:g}]")
    path = Path(path)
    if not path.exists():
        raise ClvitError(f"{path}: no such file or folder")
    keep = set(labels) if labels else None
    reader = {"cvat": read_cvat_xml, "coco": read_coco_json, "labelme": read_labelme_json}[fmt]
    return reader(path, width_px=width_px, labels=keep, report=report)


def import_hand_labels(project, path: str | os.PathLike, fmt: str, by: str,
                       width_px: float = DEFAULT_LINE_WIDTH_PX, labels: Iterable[str] | None = None,
                       dry_run: bool = False) -> dict:
    """Read an annotation file and save each image's mask as the hand label of the project
    frame with the same name (matched by file name, then by stem; folders are ignored).

    All names are checked first, so a file that names an unknown frame or has the wrong
    image size changes nothing. Returns {"imported", "frames", "unmatched", "labels"}.
    """
    report = ImportReport()
    items = read_labels(path, fmt, width_px=width_px, labels=labels, report=report)
    by_file, by_stem = {}, {}
    for frame in project.frames():
        image = Path(frame.image)
        by_file[image.name] = frame
        by_stem.setdefault(image.stem, []).append(frame)
    matched, unmatched = [], []
    for item in items:
        base = Path(item.name.replace("\\", "/")).name
        frame = by_file.get(base)
        if frame is None and len(by_stem.get(Path(base).stem, [])) == 1:
            frame = by_stem[Path(base).stem][0]
        if frame is None:
            unmatched.append(item.name)
            continue
        matched.append((frame, item))
    if unmatched:
        shown = ", ".join(unmatched[:5]) + (" ..." if len(unmatched) > 5 else "")
        raise ClvitError(f"{path}: {len(unmatched)} image(s) match no frame of the project: {shown}")
    for frame, item in matched:
        h, w = read_image(project.image_path(frame)).shape[:2]
        if (w, h) != (item.width, item.height):
            raise ClvitError(f"{path}: image {item.name!r} is {item.width}x{item.height} in the file "
                             f"but frame {frame.name} is {w}x{h}")
    if not dry_run:
        from tqdm import tqdm

        for frame, item in tqdm(matched, desc=f"import {fmt}", unit="label", disable=len(matched) < 20):
            project.save_hand_label(frame.id, item.mask(), by=by, source=fmt, geometry=item.geometry(fmt))
    return {"imported": 0 if dry_run else len(matched), "frames": [f.name for f, _ in matched],
            "unmatched": unmatched, "labels": dict(report.labels)}
