"""Annotation files into a project: read any of the formats, match images to frames, save.

import_hand_labels(project, "annotations.xml", "cvat", by="alice")   # what `clvit weak import` runs
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

from ...errors import ClvitError
from ...io import image_size, read_image
from .coco import read_coco_json
from .cvat import EXPORT_KEY, read_cvat_xml
from .labelme import read_labelme_json
from .labels import ImageLabel, ImportReport
from .shapes import DEFAULT_LINE_WIDTH_PX, MAX_LINE_WIDTH_PX

FORMATS = ("cvat", "coco", "labelme")


def read_labels(
    path: str | os.PathLike,
    fmt: str,
    width_px: float = DEFAULT_LINE_WIDTH_PX,
    labels: Iterable[str] | None = None,
    report: ImportReport | None = None,
    frame_size=None,
) -> list[ImageLabel]:
    """Read an annotation file (or, for LabelMe, a folder of them) in format `fmt`.

    `width_px` is the drawn width of polylines that do not carry their own; `labels` keeps
    only shapes with these annotation labels (default: all); a label that no caveline shape
    of the file carries is an error, naming the labels the file has. Images without any kept
    shape are left out: in CVAT and COCO an image without shapes usually means "not
    annotated". `report` collects what else the reader saw (clvit.weak.formats.labels).
    `frame_size(name)` -> (width, height) of the frame an image goes to, or None: a file
    that claims another size is refused before anything is drawn at the claimed size.
    """
    if fmt not in FORMATS:
        raise ClvitError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if not 0.5 <= width_px <= MAX_LINE_WIDTH_PX:
        raise ClvitError(f"--width-px {width_px:g}: expected a number in [0.5, {MAX_LINE_WIDTH_PX:g}]")
    path = Path(path)
    if not path.exists():
        raise ClvitError(f"{path}: no such file or folder")
    keep = set(labels) if labels else None
    report = ImportReport() if report is None else report
    reader = {"cvat": read_cvat_xml, "coco": read_coco_json, "labelme": read_labelme_json}[fmt]
    items = reader(path, width_px=width_px, labels=keep, report=report, frame_size=frame_size)
    found = {label for item in items for label in item.labels}
    for label in sorted(keep - found if keep else ()):
        has = ", ".join(sorted(report.labels_seen)) or "none"
        raise ClvitError(f"{path}: --label {label!r} matches no caveline shape (labels in the file: {has})")
    return items


def import_hand_labels(
    project,
    path: str | os.PathLike,
    fmt: str,
    by: str,
    width_px: float = DEFAULT_LINE_WIDTH_PX,
    labels: Iterable[str] | None = None,
    dry_run: bool = False,
) -> dict:
    """Read an annotation file and save each image's mask as the hand label of the project
    frame with the same name (matched by file name, then by stem; folders are ignored).

    A CVAT image whose shapes are all still machine-made (source "auto", as `export_cvat`
    writes them, none deleted) is an untouched prediction, not a hand label: it is left as
    it is. One whose exported prediction the annotator deleted (no shape left) is a
    correction: its hand label says "no caveline here".

    Everything is checked first (every image matches a frame, once, with the frame's size),
    so a file with a problem changes nothing. Returns {"imported", "frames", "unmatched",
    "labels", "shapes": {"imported", "skipped"} (counts by kind), "untouched_predictions",
    "deleted_predictions"}.
    """
    by_file, by_stem = {}, {}
    for frame in project.frames():
        image = Path(frame.image)
        by_file[image.name] = frame
        by_stem.setdefault(image.stem, []).append(frame)

    def frame_of(name: str):
        base = Path(name.replace("\\", "/")).name
        frame = by_file.get(base)
        if frame is None and len(by_stem.get(Path(base).stem, [])) == 1:
            frame = by_stem[Path(base).stem][0]
        return frame

    sizes: dict[int, tuple[int, int]] = {}

    def frame_size(name: str) -> tuple[int, int] | None:
        frame = frame_of(name)
        if frame is not None and frame.id not in sizes:
            image = project.image_path(frame)
            image_size(image)  # the header first: a bomb among the frames is refused undecoded
            height, width = read_image(image).shape[:2]  # as decoded: EXIF orientation applied
            sizes[frame.id] = width, height
        return sizes[frame.id] if frame is not None else None

    report = ImportReport()
    items = read_labels(path, fmt, width_px=width_px, labels=labels, report=report, frame_size=frame_size)
    matched, unmatched = [], []
    for item in items:
        frame = frame_of(item.name)
        if frame is None:
            unmatched.append(item.name)
        else:
            matched.append((frame, item))
    if unmatched:
        shown = ", ".join(unmatched[:5]) + (" ..." if len(unmatched) > 5 else "")
        raise ClvitError(f"{path}: {len(unmatched)} image(s) match no frame of the project: {shown}")
    exported = project.config.get(EXPORT_KEY, {}) if fmt == "cvat" else {}
    deleted = []
    for name in report.empty_images:
        frame = frame_of(name)
        if frame is not None and exported.get(frame.name, 0) > 0:
            matched.append((frame, ImageLabel(name, None, None, [], [])))
            deleted.append(frame.name)
    _refuse_repeated_frames(path, matched)
    untouched = [f.name for f, item in matched if item.machine_made and len(item.shapes) >= exported.get(f.name, 0)]
    matched = [(f, item) for f, item in matched if f.name not in untouched]
    for k, (frame, item) in enumerate(matched):
        if item.width is None:  # sized ones were checked against their frame by the reader
            matched[k] = (frame, item.sized(*frame_size(item.name), f"{path}: {item.name}"))
    if not dry_run:
        from tqdm import tqdm

        for frame, item in tqdm(matched, desc=f"import {fmt}", unit="label", disable=len(matched) < 20):
            project.save_hand_label(frame.id, item.mask(), by=by, source=fmt, geometry=item.geometry(fmt))
    return {
        "imported": 0 if dry_run else len(matched),
        "frames": [f.name for f, _ in matched],
        "unmatched": unmatched,
        "labels": dict(Counter(label for _, i in matched for label in i.labels)),
        "shapes": {
            "imported": dict(Counter(kind for _, i in matched for kind in i.kinds)),
            "skipped": dict(report.skipped),
        },
        "untouched_predictions": untouched,
        "deleted_predictions": deleted,
    }


def _refuse_repeated_frames(path, matched: list) -> None:
    """Two images of one file on one frame would overwrite each other (CVAT project exports
    repeat frame names across tasks and subsets)."""
    names: dict[str, list[str]] = {}
    for frame, item in matched:
        names.setdefault(frame.name, []).append(item.name)
    repeated = {frame: images for frame, images in names.items() if len(images) > 1}
    if repeated:
        shown = "; ".join(f"{frame} as {', '.join(images)}" for frame, images in list(repeated.items())[:5])
        raise ClvitError(
            f"{path}: {len(repeated)} frame(s) named more than once in the file: {shown}"
            f"{' ...' if len(repeated) > 5 else ''}; import one task or subset at a time"
        )


def format_import(result: dict, path, dry_run: bool = False) -> str:
    """The line `clvit weak import` prints."""
    labels = ", ".join(f"{n} {name or '(no label)'}" for name, n in sorted(result["labels"].items()))
    text = f"{'would import' if dry_run else 'imported'} {len(result['frames'])} hand labels from {path} ({labels})"
    skipped = result["shapes"]["skipped"]
    if skipped:
        kinds = ", ".join(f"{n} {kind}" for kind, n in sorted(skipped.items()))
        text += f"; skipped {sum(skipped.values())} shapes ({kinds})"
    if result["untouched_predictions"]:
        text += f"; {len(result['untouched_predictions'])} untouched predictions left as they are"
    if result["deleted_predictions"]:
        text += f"; {len(result['deleted_predictions'])} deleted predictions saved as 'no caveline'"
    return text
