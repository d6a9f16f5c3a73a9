"""Shapes to pixels and back: the one place a hand label's geometry becomes a mask.

Every label is kept as *geometry*: a list of shapes in the image's pixel coordinates (origin at
the top-left corner of the top-left pixel, as CVAT, COCO and LabelMe use), the same shapes the
review app's drawing tool sends:

    {"type": "polyline", "points": [[x, y], ...], "width_px": 5, "erase": false}
        every pixel whose centre lies within width_px / 2 of the line is caveline
        (a one-point polyline is a dot of that diameter: a brush click);
    {"type": "polygon", "points": [[x, y], ...], "erase": false}
        filled with COCO's rasteriser (pycocotools), so a polygon means the same everywhere;
    {"type": "rle", "size": [height, width], "counts": "<COCO compressed RLE>"}

Shapes apply in order; ``"erase": true`` clears instead of drawing (the eraser).
`validate_shapes` checks shapes from an untrusted source; `mask_to_polygons` and
`mask_to_rle_shape` go the other way, from a mask to shapes.
"""

from __future__ import annotations

import math
import warnings
from typing import Iterable

import cv2
import numpy as np

from ...errors import ClvitError

DEFAULT_LINE_WIDTH_PX = 5.0
MAX_LINE_WIDTH_PX = 200.0
MAX_POINTS_PER_SHAPE = 20_000
MAX_SHAPES = 5_000
SHAPE_TYPES = ("polyline", "polygon", "rle")


def render_caveline_mask(shapes: Iterable[dict], width: int, height: int,
                         base: np.ndarray | None = None) -> np.ndarray:
    """Draw `shapes` (see the module docstring) into a uint8 {0, 1} mask of height x width.

    `base` (HxW, non-zero = caveline) is the starting mask, e.g. a prediction to correct
    with brush and eraser strokes; without it drawing starts from an empty mask.
    """
    if base is not None:
        base = np.asarray(base)
        if base.shape != (height, width):
            raise ClvitError(f"base mask is {base.shape[1]}x{base.shape[0]}, expected {width}x{height}")
        mask = (base > 0).astype(np.uint8)
    else:
        mask = np.zeros((height, width), np.uint8)
    for shape in shapes:
        mask[_shape_pixels(shape, width, height)] = 0 if shape.get("erase") else 1
    return mask


def _shape_pixels(shape: dict, width: int, height: int) -> np.ndarray:
    kind = shape["type"]
    if kind == "polyline":
        return polyline_pixels(shape["points"], float(shape.get("width_px", DEFAULT_LINE_WIDTH_PX)), width, height)
    if kind == "polygon":
        from pycocotools import mask as coco_mask

        flat = [float(v) for point in shape["points"] for v in point]
        rles = coco_mask.frPyObjects([flat], height, width)
        return _coco_decode(coco_mask.merge(rles)).astype(bool)
    if kind == "rle":
        return decode_rle(shape, width, height).astype(bool)
    raise ClvitError(f"shape type {kind!r}: expected one of {', '.join(SHAPE_TYPES)}")


def polyline_pixels(points, width_px: float, width: int, height: int) -> np.ndarray:
    """Pixels whose centre lies within width_px / 2 of the polyline through `points` ([x, y]
    pairs, corner origin; one point: a dot of that diameter), as a bool HxW array.

    The distance from each pixel centre to each segment is computed exactly, over the
    segment's bounding box grown by the radius. So a horizontal line on a pixel boundary
    covers exactly W rows for an even W, and one through pixel centres W rows for an odd W:
    >>> polyline_pixels([[0, 2], [4, 2]], 2, 4, 4)[:, 1].nonzero()[0].tolist()
    [1, 2]
    >>> polyline_pixels([[0, 1.5], [4, 1.5]], 3, 4, 4)[:, 1].nonzero()[0].tolist()
    [0, 1, 2]
    """
    radius = width_px / 2.0
    limit = radius * radius + 1e-9  # "within": a centre exactly at the radius is in
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    out = np.zeros((height, width), bool)
    for a, b in zip(pts, pts[1:]) if len(pts) > 1 else [(pts[0], pts[0])]:
        x0, x1 = max(0, math.floor(min(a[0], b[0]) - radius)), min(width, math.ceil(max(a[0], b[0]) + radius))
        y0, y1 = max(0, math.floor(min(a[1], b[1]) - radius)), min(height, math.ceil(max(a[1], b[1]) + radius))
        if x0 >= x1 or y0 >= y1:
            continue  # outside the image
        px = np.arange(x0, x1) + 0.5 - a[0]             # pixel centres relative to a
        py = (np.arange(y0, y1) + 0.5 - a[1])[:, None]
        dx, dy = b - a
        length2 = dx * dx + dy * dy
        t = np.clip((px * dx + py * dy) / length2, 0.0, 1.0) if length2 > 0 else 0.0  # nearest point: a + t (b - a)
        out[y0:y1, x0:x1] |= (px - t * dx) ** 2 + (py - t * dy) ** 2 <= limit
    return out


def decode_rle(shape: dict, width: int, height: int) -> np.ndarray:
    from pycocotools import mask as coco_mask

    size = [int(v) for v in shape["size"]]
    if size != [height, width]:
        raise ClvitError(f"RLE of size {size[1]}x{size[0]} on an image of {width}x{height}")
    counts = shape["counts"]
    rle = {"size": size, "counts": counts}
    if isinstance(counts, list):  # uncompressed COCO RLE
        rle = coco_mask.frPyObjects(rle, height, width)
    else:
        rle["counts"] = counts.encode("ascii") if isinstance(counts, str) else counts
    try:
        return _coco_decode(rle)
    except Exception as e:  # pycocotools raises plain exceptions on corrupt counts
        raise ClvitError(f"RLE cannot be decoded ({e})") from None


def _coco_decode(rle: dict) -> np.ndarray:
    from pycocotools import mask as coco_mask

    with warnings.catch_warnings():  # pycocotools 2.0.x vs numpy 2: a harmless copy= deprecation
        warnings.simplefilter("ignore", DeprecationWarning)
        return coco_mask.decode(rle)


def mask_to_rle_shape(mask: np.ndarray) -> dict:
    """A mask as an "rle" shape (COCO compressed RLE, JSON-able)."""
    from pycocotools import mask as coco_mask

    rle = coco_mask.encode(np.asfortranarray((np.asarray(mask) > 0).astype(np.uint8)))
    return {"type": "rle", "size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}


def validate_shapes(shapes, width: int, height: int, where: str = "shapes") -> list[dict]:
    """Check shapes from an untrusted source (a browser, a file); return them normalised.

    Raises ClvitError naming the first problem. Coordinates may lie outside the image (they
    are clipped when drawn) but must be finite and within a generous margin.
    """
    if not isinstance(shapes, list) or len(shapes) > MAX_SHAPES:
        raise ClvitError(f"{where}: expected a list of at most {MAX_SHAPES} shapes")
    margin = 4 * max(width, height)
    out = []
    for i, shape in enumerate(shapes):
        at = f"{where}[{i}]"
        if not isinstance(shape, dict):
            raise ClvitError(f"{at}: expected an object")
        kind = shape.get("type")
        if kind not in SHAPE_TYPES:
            raise ClvitError(f"{at}: type {kind!r}, expected one of {', '.join(SHAPE_TYPES)}")
        erase = shape.get("erase", False)
        if not isinstance(erase, bool):
            raise ClvitError(f"{at}: erase must be true or false")
        if kind == "rle":
            size, counts = shape.get("size"), shape.get("counts")
            if size != [height, width]:
                raise ClvitError(f"{at}: size must be [{height}, {width}]")
            if not isinstance(counts, (str, list)):
                raise ClvitError(f"{at}: counts must be a COCO RLE string or list")
            out.append({"type": "rle", "size": size, "counts": counts, "erase": erase})
            continue
        points = shape.get("points")
        least = 1 if kind == "polyline" else 3
        if not isinstance(points, list) or not least <= len(points) <= MAX_POINTS_PER_SHAPE:
            raise ClvitError(f"{at}: points must be a list of {least} to {MAX_POINTS_PER_SHAPE} [x, y] pairs")
        clean = []
        for p in points:
            if (not isinstance(p, (list, tuple)) or len(p) != 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
                    or not all(math.isfinite(v) and -margin <= v <= margin for v in p)):
                raise ClvitError(f"{at}: bad point {p!r} (expected [x, y] numbers in pixels)")
            clean.append([float(p[0]), float(p[1])])
        item = {"type": kind, "points": clean, "erase": erase}
        if kind == "polyline":
            w = shape.get("width_px", DEFAULT_LINE_WIDTH_PX)
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0.5 <= w <= MAX_LINE_WIDTH_PX:
                raise ClvitError(f"{at}: width_px must be a number in [0.5, {MAX_LINE_WIDTH_PX:g}]")
            item["width_px"] = float(w)
        out.append(item)
    return out


def mask_to_polygons(mask: np.ndarray, min_area_px: float = 1.0) -> list[list[list[float]]]:
    """Outer outlines of a mask's regions as polygons in corner-origin pixel coordinates.

    The outline runs along the outer edges of the boundary pixels (OpenCV traces pixel
    centres; tracing a 2x upscaled mask and halving gives the pixel edges), so filling the
    polygon gives back the region. Holes are not kept: CVAT polygons have none.
    """
    binary = (np.asarray(mask) > 0).astype(np.uint8)
    big = cv2.resize(binary, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(big, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polygons = []
    for contour in contours:
        points = contour.reshape(-1, 2).astype(np.float64)
        # In the 2x grid a region spans [2i, 2i+1] in centres -> edges [i, i+1] in the original.
        points = (points + np.where(points % 2 == 1, 1.0, 0.0)) / 2.0
        if len(points) >= 3 and cv2.contourArea(points.astype(np.float32)) >= min_area_px:
            polygons.append(points.tolist())
    return polygons
