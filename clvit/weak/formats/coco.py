"""COCO instances JSON: polygons (filled) and RLE, compressed or not (decoded by pycocotools)."""

from __future__ import annotations

import os
from pathlib import Path

from ...errors import ClvitError
from .labels import ImageLabel, ImportReport, check_claimed_size, read_json
from .shapes import DEFAULT_LINE_WIDTH_PX, validate_shapes


def read_coco_json(
    path: str | os.PathLike,
    width_px: float = DEFAULT_LINE_WIDTH_PX,
    labels: set[str] | None = None,
    report: ImportReport | None = None,
    frame_size=None,
) -> list[ImageLabel]:
    """COCO instances JSON: each annotation's polygons (filled) or RLE; `labels` filters by
    category name. A box alone (``"segmentation": []``, as CVAT's COCO export writes every
    box) draws no caveline: it is skipped, not read as an empty label. (`width_px` is
    unused: COCO has no polylines.) Each image's size is checked (`check_claimed_size`, with
    `frame_size`) and RLE counts are checked without drawing them."""
    path = Path(path)
    report = ImportReport() if report is None else report
    data = read_json(path)
    if (
        not isinstance(data, dict)
        or not isinstance(data.get("images"), list)
        or not isinstance(data.get("annotations"), list)
    ):
        raise ClvitError(f"{path}: not COCO JSON (expected an object with 'images' and 'annotations' lists)")
    if not isinstance(data.get("categories", []), list):
        raise ClvitError(f"{path}: 'categories' must be a list")
    categories = {
        c["id"]: str(c.get("name", ""))
        for c in data.get("categories", [])
        if isinstance(c, dict) and _is_id(c.get("id"))
    }
    images = {}
    for image in data["images"]:
        try:
            image_id, entry = image["id"], (str(image["file_name"]), int(image["width"]), int(image["height"]))
        except (KeyError, TypeError, ValueError, OverflowError):
            raise ClvitError(f"{path}: every image needs id, file_name, width and height") from None
        check_claimed_size(str(path), entry[0], entry[1], entry[2], frame_size)
        if not _is_id(image_id):
            raise ClvitError(f"{path}: image id {image_id!r} is not a number or a string")
        if image_id in images:
            raise ClvitError(f"{path}: image id {image_id!r} appears more than once")
        images[image_id] = entry
    per_image: dict[int, ImageLabel] = {}
    for ann in data["annotations"]:
        at = f"{path}: annotation {ann.get('id')!r}" if isinstance(ann, dict) else f"{path}: annotation"
        if not isinstance(ann, dict) or not _is_id(ann.get("image_id")) or ann["image_id"] not in images:
            raise ClvitError(f"{at}: image_id does not name an image of the file")
        label = categories.get(ann.get("category_id"), "") if _is_id(ann.get("category_id")) else ""
        segmentation = ann.get("segmentation")
        kind = "rle" if isinstance(segmentation, dict) else "polygon" if segmentation else "box"
        if kind == "box" or (labels is not None and label not in labels):
            report.skip(kind, label)
            continue
        name, width, height = images[ann["image_id"]]
        if isinstance(segmentation, list):  # polygons: flat [x1, y1, x2, y2, ...] lists
            shapes = []
            for flat in segmentation:
                if not isinstance(flat, list) or len(flat) < 6 or len(flat) % 2:
                    raise ClvitError(f"{at}: a polygon needs at least 3 points as [x1, y1, x2, y2, ...]")
                shapes.append({"type": "polygon", "points": [flat[i : i + 2] for i in range(0, len(flat), 2)]})
        elif isinstance(segmentation, dict) and "counts" in segmentation and "size" in segmentation:
            shapes = [{"type": "rle", "size": segmentation["size"], "counts": segmentation["counts"]}]
        else:
            raise ClvitError(f"{at}: segmentation must be a list of polygons or an RLE object")
        item = per_image.setdefault(ann["image_id"], ImageLabel(name, width, height, [], []))
        item.shapes += validate_shapes(shapes, width, height, at)
        item.labels += [label] * len(shapes)
        item.kinds += [kind] * len(shapes)
        report.keep(label)
    return list(per_image.values())


def _is_id(value) -> bool:
    """COCO ids are numbers (or, in some exports, strings); anything else names nothing."""
    return isinstance(value, (int, str)) and not isinstance(value, bool)
