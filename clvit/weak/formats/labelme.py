"""LabelMe JSON, one file per image (or a folder of them): ``linestrip`` / ``line`` (drawn with a
width), ``polygon`` / ``rectangle`` (filled)."""

from __future__ import annotations

import os
from pathlib import Path

from ...errors import ClvitError
from .labels import ImageLabel, ImportReport, check_claimed_size, read_json
from .shapes import DEFAULT_LINE_WIDTH_PX

_LABELME_LINES = ("linestrip", "line")
_LABELME_AREAS = ("polygon", "rectangle")
IGNORE_LABEL = "__ignore__"  # LabelMe's (and labelme2coco's) "leave this region out"


def read_labelme_json(
    path: str | os.PathLike,
    width_px: float = DEFAULT_LINE_WIDTH_PX,
    labels: set[str] | None = None,
    report: ImportReport | None = None,
    frame_size=None,
) -> list[ImageLabel]:
    """LabelMe JSON, one file per image (or a folder of them): linestrip and line shapes
    (drawn `width_px` wide), polygon and rectangle shapes (filled); other shape types
    (point, circle, mask, ...) and "__ignore__" regions are not cavelines and are skipped.
    Old files without imageWidth / imageHeight give labels of unknown size (`ImageLabel.sized`
    sets it from the frame they are imported to). A claimed size is checked
    (`check_claimed_size`, with `frame_size`)."""
    path = Path(path)
    report = ImportReport() if report is None else report
    files = sorted(path.glob("*.json")) if path.is_dir() else [path]
    if not files:
        raise ClvitError(f"{path}: no LabelMe .json files in this folder")
    out = []
    for file in files:
        data = read_json(file)
        if not isinstance(data, dict) or not isinstance(data.get("shapes"), list):
            raise ClvitError(f"{file}: not LabelMe JSON (expected an object with a 'shapes' list)")
        try:
            name = str(data["imagePath"])
            sized = data.get("imageWidth") is not None or data.get("imageHeight") is not None
            width, height = (int(data["imageWidth"]), int(data["imageHeight"])) if sized else (None, None)
        except (KeyError, TypeError, ValueError, OverflowError):
            raise ClvitError(f"{file}: needs imagePath, and integer imageWidth and imageHeight (or neither)") from None
        if sized:
            check_claimed_size(str(file), name, width, height, frame_size)
        shapes, shape_labels, kinds = [], [], []
        for i, s in enumerate(data["shapes"]):
            if not isinstance(s, dict):
                raise ClvitError(f"{file}: shapes[{i}] is not an object")
            kind = s.get("shape_type") or "polygon"  # old LabelMe files leave it out
            label = str(s.get("label", ""))
            if label == IGNORE_LABEL:
                report.skip(IGNORE_LABEL, label)
                continue
            if kind not in _LABELME_LINES + _LABELME_AREAS or (labels is not None and label not in labels):
                report.skip(str(kind), label)
                continue
            points = s.get("points")
            if kind == "rectangle":
                if not isinstance(points, list) or len(points) != 2:
                    raise ClvitError(f"{file}: shapes[{i}]: a rectangle needs 2 corner points")
                try:
                    (x0, y0), (x1, y1) = points
                except (TypeError, ValueError):
                    raise ClvitError(f"{file}: shapes[{i}]: a rectangle needs 2 [x, y] corner points") from None
                points = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
            shape = {"type": "polyline" if kind in _LABELME_LINES else "polygon", "points": points}
            if kind in _LABELME_LINES:
                shape["width_px"] = width_px
            shapes.append(shape)
            shape_labels.append(label)
            kinds.append(kind)
            report.keep(label)
        if shapes:
            item = ImageLabel(name, None, None, shapes, shape_labels, kinds)
            out.append(item.sized(width, height, str(file)) if sized else item)
    return out
