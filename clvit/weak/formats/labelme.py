"""LabelMe JSON, one file per image (or a folder of them): ``linestrip`` / ``line`` (drawn with a
width), ``polygon`` / ``rectangle`` (filled)."""

from __future__ import annotations

import os
from pathlib import Path

from ...errors import ClvitError
from .labels import ImageLabel, ImportReport, read_json
from .shapes import DEFAULT_LINE_WIDTH_PX, validate_shapes

_LABELME_LINES = ("linestrip", "line")
_LABELME_AREAS = ("polygon", "rectangle")


def read_labelme_json(path: str | os.PathLike, width_px: float = DEFAULT_LINE_WIDTH_PX,
                      labels: set[str] | None = None, report: ImportReport | None = None) -> list[ImageLabel]:
    """LabelMe JSON, one file per image (or a folder of them): linestrip and line shapes
    (drawn `width_px` wide), polygon and rectangle shapes (filled); other shape types
    (point, circle, ...) are not cavelines and are skipped."""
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
            width, height = int(data["imageWidth"]), int(data["imageHeight"])
        except (KeyError, TypeError, ValueError):
            raise ClvitError(f"{file}: needs imagePath, imageWidth and imageHeight") from None
        shapes, shape_labels = [], []
        for i, s in enumerate(data["shapes"]):
            if not isinstance(s, dict):
                raise ClvitError(f"{file}: shapes[{i}] is not an object")
            kind = s.get("shape_type") or "polygon"  # old LabelMe files leave it out
            label = str(s.get("label", ""))
            if kind not in _LABELME_LINES + _LABELME_AREAS or (labels is not None and label not in labels):
                report.skip(str(kind))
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
            report.keep(kind, label)
        if shapes:
            out.append(ImageLabel(name, width, height, validate_shapes(shapes, width, height, str(file)),
                                  shape_labels))
    return out
