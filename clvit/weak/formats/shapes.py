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
from collections.abc import Iterable

import cv2
import numpy as np

from ...errors import ClvitError

DEFAULT_LINE_WIDTH_PX = 5.0
MAX_LINE_WIDTH_PX = 200.0
MAX_POINTS_PER_SHAPE = 20_000
MAX_SHAPES = 5_000
SHAPE_TYPES = ("polyline", "polygon", "rle")


def render_caveline_mask(shapes: Iterable[dict], width: int, height: int, base: np.ndarray | None = None) -> np.ndarray:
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
    for a, b in zip(pts, pts[1:], strict=False) if len(pts) > 1 else [(pts[0], pts[0])]:
        x0, x1 = max(0, math.floor(min(a[0], b[0]) - radius)), min(width, math.ceil(max(a[0], b[0]) + radius))
        y0, y1 = max(0, math.floor(min(a[1], b[1]) - radius)), min(height, math.ceil(max(a[1], b[1]) + radius))
        if x0 >= x1 or y0 >= y1:
            continue  # outside the image
        px = np.arange(x0, x1) + 0.5 - a[0]  # pixel centres relative to a
        py = (np.arange(y0, y1) + 0.5 - a[1])[:, None]
        dx, dy = b - a
        length2 = dx * dx + dy * dy
        t = np.clip((px * dx + py * dy) / length2, 0.0, 1.0) if length2 > 0 else 0.0  # nearest point: a + t (b - a)
        out[y0:y1, x0:x1] |= (px - t * dx) ** 2 + (py - t * dy) ** 2 <= limit
    return out


def decode_rle(shape: dict, width: int, height: int) -> np.ndarray:
    """An "rle" shape as a uint8 {0, 1} HxW mask; its counts are checked first (`rle_runs`)."""
    size = shape.get("size")
    if size != [height, width]:
        raise ClvitError(f"RLE of size {size!r} on an image of {width}x{height} (expected [{height}, {width}])")
    runs = rle_runs(shape.get("counts"), width, height)
    values = np.repeat((np.arange(len(runs)) % 2).astype(np.uint8), runs)  # runs alternate, from 0
    return np.ascontiguousarray(values.reshape(width, height).T)  # COCO runs go down the columns


def rle_runs(counts, width: int, height: int, where: str = "RLE") -> np.ndarray:
    """COCO RLE counts as run lengths (int64), checked before anything is drawn from them:
    each run non-negative, all of them adding up to width x height.

    `counts` is either the uncompressed list of run lengths (background first, down the
    columns) or COCO's compressed string: each number in 5-bit groups, low group first, one
    character per group (value + 48; 0x20 set: another group follows; 0x10 in the last group:
    negative), and from the fourth number on the difference to the number two before. So
    "52" is 5 then 2 ("5" is 53 - 48), and ";" (59) is 11:
    >>> rle_runs("52", 7, 1).tolist(), rle_runs("0;", 11, 1).tolist(), rle_runs([0, 11], 11, 1).tolist()
    ([5, 2], [0, 11], [0, 11])
    >>> rle_runs("12", 2, 2)
    Traceback (most recent call last):
    clvit.errors.ClvitError: RLE: run lengths add up to 3, expected 4 (= 2x2)
    """
    if isinstance(counts, (str, bytes)):
        runs = _compressed_rle_runs(counts, where)
    elif isinstance(counts, list):
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in counts):
            raise ClvitError(f"{where}: counts must be whole numbers")
        runs = np.asarray([min(max(v, -1), width * height + 1) for v in counts], np.int64)  # no overflow
    else:
        raise ClvitError(f"{where}: counts must be a COCO RLE string or a list of run lengths")
    if ((runs < 0) | (runs > width * height)).any():  # also keeps the sum below from overflowing
        raise ClvitError(f"{where}: a run length is negative or longer than the image")
    total = int(runs.sum())
    if total != width * height:
        raise ClvitError(f"{where}: run lengths add up to {total}, expected {width * height} (= {width}x{height})")
    return runs


_MAX_RLE_GROUPS = 12  # 5 bits each: numbers up to 2^59, far beyond any image


def _compressed_rle_runs(counts: str | bytes, where: str) -> np.ndarray:
    try:
        text = counts.encode("ascii") if isinstance(counts, str) else bytes(counts)
    except UnicodeEncodeError:
        raise ClvitError(f"{where}: compressed counts must be ASCII") from None
    groups = np.frombuffer(text, np.uint8).astype(np.int64) - 48
    if ((groups < 0) | (groups > 63)).any():
        raise ClvitError(f"{where}: compressed counts hold a character outside '0'..'o'")
    if len(groups) == 0:
        return np.zeros(0, np.int64)
    more = (groups & 0x20) != 0
    if more[-1]:
        raise ClvitError(f"{where}: compressed counts end in the middle of a number")
    ends = np.flatnonzero(~more)
    starts = np.concatenate([[0], ends[:-1] + 1])
    n_groups = ends - starts + 1
    if n_groups.max() > _MAX_RLE_GROUPS:
        raise ClvitError(f"{where}: compressed counts hold a number of more than {_MAX_RLE_GROUPS} groups")
    position = np.arange(len(groups)) - np.repeat(starts, n_groups)
    values = np.add.reduceat((groups & 0x1F) << (5 * position), starts)
    negative = (groups[ends] & 0x10) != 0
    values = np.where(negative, values - (np.int64(1) << (5 * n_groups)), values)
    if (np.abs(values) > np.iinfo(np.int64).max // max(len(values), 1)).any():  # so the sums cannot overflow
        raise ClvitError(f"{where}: compressed counts hold a number too large for any image")
    # Each stored number is a run, or from the fourth on a run minus the run two before: the
    # even and the odd runs are running sums (the first run stands alone).
    runs = values.copy()
    runs[1::2] = np.cumsum(values[1::2])
    runs[2::2] = np.cumsum(values[2::2])
    return runs


def rle_shape_from_runs(runs, width: int, height: int) -> dict:
    """Checked run lengths (`rle_runs`) as an "rle" shape in COCO's compressed form, without
    drawing the mask."""
    from pycocotools import mask as coco_mask

    rle = coco_mask.frPyObjects({"size": [height, width], "counts": [int(v) for v in runs]}, height, width)
    return {"type": "rle", "size": [height, width], "counts": rle["counts"].decode("ascii")}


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
            runs = rle_runs(counts, width, height, at)
            out.append({**rle_shape_from_runs(runs, width, height), "erase": erase})
            continue
        points = shape.get("points")
        least = 1 if kind == "polyline" else 3
        if not isinstance(points, list) or not least <= len(points) <= MAX_POINTS_PER_SHAPE:
            raise ClvitError(f"{at}: points must be a list of {least} to {MAX_POINTS_PER_SHAPE} [x, y] pairs")
        clean = []
        for p in points:
            if (
                not isinstance(p, (list, tuple))
                or len(p) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
                or not all(-margin <= v <= margin for v in p)
            ):  # NaN fails too; no float(huge int)
                raise ClvitError(f"{at}: bad point {repr(p)[:40]} (expected [x, y] numbers in pixels)")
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
