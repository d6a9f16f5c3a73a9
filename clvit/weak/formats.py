"""Hand labels in and predictions out, in the formats annotators already use.

Imports turn an annotation file into one caveline mask per image:

- CVAT "CVAT for images 1.1" XML: ``<polyline>`` (drawn with a width), ``<polygon>`` (filled),
  ``<mask>`` (CVAT's run-length brush masks);
- COCO JSON: polygons (filled) and RLE, compressed or not (decoded by pycocotools);
- LabelMe JSON (one file per image, or a folder of them): ``linestrip`` / ``line`` (drawn
  with a width), ``polygon`` / ``rectangle`` (filled).

Every label is kept as *geometry* too: a list of shapes in the image's pixel coordinates
(origin at the top-left corner of the top-left pixel, as CVAT, COCO and LabelMe use), the
same shapes the review app's drawing tool sends. `render_caveline_mask` is the one place
that turns shapes into pixels:

    {"type": "polyline", "points": [[x, y], ...], "width_px": 5, "erase": false}
        every pixel whose centre lies within width_px / 2 of the line is caveline
        (a one-point polyline is a dot of that diameter: a brush click);
    {"type": "polygon", "points": [[x, y], ...], "erase": false}
        filled with COCO's rasteriser (pycocotools), so a polygon means the same everywhere;
    {"type": "rle", "size": [height, width], "counts": "<COCO compressed RLE>"}

Shapes apply in order; ``"erase": true`` clears instead of drawing (the eraser).

Export writes the predicted masks as CVAT XML, so a team can correct them in CVAT instead.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from ..errors import ClvitError
from ..io import atomic_open, read_image, read_mask

FORMATS = ("cvat", "coco", "labelme")
DEFAULT_LINE_WIDTH_PX = 5.0
MAX_LINE_WIDTH_PX = 200.0
MAX_POINTS_PER_SHAPE = 20_000
MAX_SHAPES = 5_000
SHAPE_TYPES = ("polyline", "polygon", "rle")
_SUBPIXEL_BITS = 4  # cv2 drawing with 1/16 px precision


@dataclasses.dataclass
class ImageLabel:
    """One image's hand label as read from an annotation file."""

    name: str                 # the image name as the file writes it (may include folders)
    width: int
    height: int
    shapes: list[dict]        # geometry, see the module docstring
    labels: list[str]         # the annotation label of each shape (e.g. "caveline")

    def mask(self) -> np.ndarray:
        """The caveline mask, uint8 HxW in {0, 1}."""
        return render_caveline_mask(self.shapes, self.width, self.height)

    def geometry(self, source: str) -> dict:
        """What `Project.save_hand_label` stores, so the label can be redrawn or re-edited."""
        return {"source": source, "width": self.width, "height": self.height, "shapes": self.shapes}


# -------------------------------------------------------------------- shapes -> pixels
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
    # Consecutive polylines of one width and kind (a brush session) are drawn in one go: the
    # union of their bands is the band of their union, and it saves a distance transform each.
    groups: list[list[dict]] = []
    for shape in shapes:
        previous = groups[-1][-1] if groups else None
        if (previous is not None and shape["type"] == previous["type"] == "polyline"
                and bool(shape.get("erase")) == bool(previous.get("erase"))
                and shape.get("width_px") == previous.get("width_px")):
            groups[-1].append(shape)
        else:
            groups.append([shape])
    for group in groups:
        value = 0 if group[0].get("erase") else 1
        mask[_shape_pixels(group, width, height)] = value
    return mask


def _shape_pixels(group: list[dict], width: int, height: int) -> np.ndarray:
    shape = group[0]
    kind = shape["type"]
    if kind == "polyline":
        return _polyline_pixels([s["points"] for s in group], float(shape.get("width_px", DEFAULT_LINE_WIDTH_PX)),
                                width, height)
    if kind == "polygon":
        from pycocotools import mask as coco_mask

        flat = [float(v) for point in shape["points"] for v in point]
        rles = coco_mask.frPyObjects([flat], height, width)
        return _coco_decode(coco_mask.merge(rles)).astype(bool)
    if kind == "rle":
        return _decode_rle(shape, width, height).astype(bool)
    raise ClvitError(f"shape type {kind!r}: expected one of {', '.join(SHAPE_TYPES)}")


def _polyline_pixels(lines: list, width_px: float, width: int, height: int) -> np.ndarray:
    """Pixels whose centre lies within width_px / 2 of any of the polylines in `lines`
    (each a list of [x, y] points).

    The lines are rasterised one pixel thin (OpenCV, sub-pixel), then widened by a distance
    threshold, which gives the same width in every direction and at the joints.
    """
    centreline = np.full((height, width), 255, np.uint8)  # distanceTransform measures to zeros
    for points in lines:
        pts = np.asarray(points, np.float64).reshape(-1, 2) - 0.5  # corner origin -> cv2's pixel centres
        pts = np.round(pts * (1 << _SUBPIXEL_BITS)).astype(np.int64)
        pts = np.clip(pts, -(1 << 28), 1 << 28).astype(np.int32)  # keep far-off points inside int32
        if len(pts) == 1:
            pts = np.concatenate([pts, pts])
        cv2.polylines(centreline, [pts.reshape(-1, 1, 2)], False, 0, 1, cv2.LINE_8, _SUBPIXEL_BITS)
    if centreline.all():  # entirely outside the image
        return np.zeros((height, width), bool)
    distance_px = cv2.distanceTransform(centreline, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return distance_px <= width_px / 2.0


def _decode_rle(shape: dict, width: int, height: int) -> np.ndarray:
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


# -------------------------------------------------------------------- readers
def read_labels(path: str | os.PathLike, fmt: str, width_px: float = DEFAULT_LINE_WIDTH_PX,
                labels: Iterable[str] | None = None) -> list[ImageLabel]:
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
    return reader(path, width_px=width_px, labels=keep)


def read_cvat_xml(path: str | os.PathLike, width_px: float = DEFAULT_LINE_WIDTH_PX,
                  labels: set[str] | None = None) -> list[ImageLabel]:
    """CVAT for images 1.1 XML: polylines (width: a numeric "width_px" or "width" attribute
    on the shape, else `width_px`), polygons, and masks."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()  # expat >= 2.4 refuses entity-expansion bombs
    except ET.ParseError as e:
        raise ClvitError(f"{path}: not valid XML ({e})") from None
    except OSError as e:
        raise ClvitError(f"{path}: cannot read ({e.strerror})") from None
    if root.tag != "annotations":
        raise ClvitError(f"{path}: not CVAT XML (root element <{root.tag}>, expected <annotations>)")
    if root.find("track") is not None and root.find("image") is None:
        raise ClvitError(f"{path}: this is 'CVAT for video' XML; export the task as 'CVAT for images 1.1'")
    out = []
    for image in root.iter("image"):
        name = image.get("name")
        try:
            width, height = int(image.get("width")), int(image.get("height"))
        except (TypeError, ValueError):
            raise ClvitError(f"{path}: <image name={name!r}> needs integer width and height") from None
        shapes, shape_labels = [], []
        for el in image:
            if el.tag not in ("polyline", "polygon", "mask"):
                continue
            label = el.get("label", "")
            if labels is not None and label not in labels:
                continue
            at = f"{path}: image {name!r}, <{el.tag} label={label!r}>"
            if el.tag == "mask":
                shapes.append(_cvat_mask_shape(el, width, height, at))
            else:
                shape = {"type": el.tag, "points": _parse_cvat_points(el.get("points", ""), at)}
                if el.tag == "polyline":
                    shape["width_px"] = _cvat_width_attribute(el, width_px, at)
                shapes.append(shape)
            shape_labels.append(label)
        if shapes:
            out.append(ImageLabel(name, width, height, validate_shapes(shapes, width, height, f"{path}: {name}"),
                                  shape_labels))
    return out


def _parse_cvat_points(text: str, at: str) -> list[list[float]]:
    try:
        points = [[float(v) for v in pair.split(",")] for pair in text.split(";") if pair.strip()]
    except ValueError:
        raise ClvitError(f"{at}: points {text[:40]!r} are not 'x,y;x,y;...' numbers") from None
    if any(len(p) != 2 for p in points):
        raise ClvitError(f"{at}: points {text[:40]!r} are not 'x,y;x,y;...' pairs")
    return points


def _cvat_width_attribute(el: ET.Element, default: float, at: str) -> float:
    for attribute in el.iter("attribute"):
        if attribute.get("name") in ("width_px", "width"):
            try:
                return float(attribute.text)
            except (TypeError, ValueError):
                raise ClvitError(f"{at}: attribute {attribute.get('name')} = {attribute.text!r} is not a number") from None
    return default


def _cvat_mask_shape(el: ET.Element, width: int, height: int, at: str) -> dict:
    """CVAT's brush mask: run lengths over its box, row by row, starting with background."""
    try:
        runs = [int(v) for v in el.get("rle", "").split(",") if v.strip()]
        left, top = int(el.get("left")), int(el.get("top"))
        box_w, box_h = int(el.get("width")), int(el.get("height"))
    except (TypeError, ValueError):
        raise ClvitError(f"{at}: needs integer rle, left, top, width, height") from None
    if box_w < 1 or box_h < 1 or left < 0 or top < 0 or left + box_w > width or top + box_h > height:
        raise ClvitError(f"{at}: box {box_w}x{box_h}+{left}+{top} does not fit the {width}x{height} image")
    if any(r < 0 for r in runs) or sum(runs) != box_w * box_h:
        raise ClvitError(f"{at}: run lengths add up to {sum(runs)}, expected {box_w * box_h} (= {box_w}x{box_h})")
    values = np.repeat(np.arange(len(runs)) % 2, runs).astype(np.uint8)
    mask = np.zeros((height, width), np.uint8)
    mask[top:top + box_h, left:left + box_w] = values.reshape(box_h, box_w)
    return mask_to_rle_shape(mask)


def read_coco_json(path: str | os.PathLike, width_px: float = DEFAULT_LINE_WIDTH_PX,
                   labels: set[str] | None = None) -> list[ImageLabel]:
    """COCO instances JSON: each annotation's polygons (filled) or RLE; `labels` filters by
    category name. (`width_px` is unused: COCO has no polylines.)"""
    path = Path(path)
    data = _read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("images"), list) \
            or not isinstance(data.get("annotations"), list):
        raise ClvitError(f"{path}: not COCO JSON (expected an object with 'images' and 'annotations' lists)")
    categories = {c.get("id"): str(c.get("name", "")) for c in data.get("categories", []) if isinstance(c, dict)}
    images = {}
    for image in data["images"]:
        try:
            images[image["id"]] = (str(image["file_name"]), int(image["width"]), int(image["height"]))
        except (KeyError, TypeError, ValueError):
            raise ClvitError(f"{path}: every image needs id, file_name, width and height") from None
    per_image: dict[int, ImageLabel] = {}
    for ann in data["annotations"]:
        at = f"{path}: annotation {ann.get('id')!r}" if isinstance(ann, dict) else f"{path}: annotation"
        if not isinstance(ann, dict) or ann.get("image_id") not in images:
            raise ClvitError(f"{at}: image_id does not name an image of the file")
        label = categories.get(ann.get("category_id"), "")
        if labels is not None and label not in labels:
            continue
        name, width, height = images[ann["image_id"]]
        segmentation = ann.get("segmentation")
        if isinstance(segmentation, list):  # polygons: flat [x1, y1, x2, y2, ...] lists
            shapes = []
            for flat in segmentation:
                if not isinstance(flat, list) or len(flat) < 6 or len(flat) % 2:
                    raise ClvitError(f"{at}: a polygon needs at least 3 points as [x1, y1, x2, y2, ...]")
                shapes.append({"type": "polygon", "points": [flat[i:i + 2] for i in range(0, len(flat), 2)]})
        elif isinstance(segmentation, dict) and "counts" in segmentation and "size" in segmentation:
            shape = {"type": "rle", "size": segmentation["size"], "counts": segmentation["counts"]}
            shape = validate_shapes([shape], width, height, at)[0]
            shapes = [mask_to_rle_shape(_decode_rle(shape, width, height))]  # one compact form
        else:
            raise ClvitError(f"{at}: segmentation must be a list of polygons or an RLE object")
        item = per_image.setdefault(ann["image_id"], ImageLabel(name, width, height, [], []))
        item.shapes += validate_shapes(shapes, width, height, at)
        item.labels += [label] * len(shapes)
    return list(per_image.values())


_LABELME_LINES = ("linestrip", "line")
_LABELME_AREAS = ("polygon", "rectangle")


def read_labelme_json(path: str | os.PathLike, width_px: float = DEFAULT_LINE_WIDTH_PX,
                      labels: set[str] | None = None) -> list[ImageLabel]:
    """LabelMe JSON, one file per image (or a folder of them): linestrip and line shapes
    (drawn `width_px` wide), polygon and rectangle shapes (filled); other shape types
    (point, circle, ...) are not cavelines and are skipped."""
    path = Path(path)
    files = sorted(path.glob("*.json")) if path.is_dir() else [path]
    if not files:
        raise ClvitError(f"{path}: no LabelMe .json files in this folder")
    out = []
    for file in files:
        data = _read_json(file)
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
        if shapes:
            out.append(ImageLabel(name, width, height, validate_shapes(shapes, width, height, str(file)),
                                  shape_labels))
    return out


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ClvitError(f"{path}: no such file") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ClvitError(f"{path}: not valid JSON ({e})") from None
    except OSError as e:
        raise ClvitError(f"{path}: cannot read ({e.strerror})") from None


# -------------------------------------------------------------------- into a project
def import_hand_labels(project, path: str | os.PathLike, fmt: str, by: str,
                       width_px: float = DEFAULT_LINE_WIDTH_PX, labels: Iterable[str] | None = None,
                       dry_run: bool = False) -> dict:
    """Read an annotation file and save each image's mask as the hand label of the project
    frame with the same name (matched by file name, then by stem; folders are ignored).

    All names are checked first, so a file that names an unknown frame or has the wrong
    image size changes nothing. Returns {"imported", "frames", "unmatched", "labels"}.
    """
    items = read_labels(path, fmt, width_px=width_px, labels=labels)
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
    label_counts: dict[str, int] = {}
    for _, item in matched:
        for label in item.labels:
            label_counts[label] = label_counts.get(label, 0) + 1
    if not dry_run:
        from tqdm import tqdm

        for frame, item in tqdm(matched, desc=f"import {fmt}", unit="label", disable=len(matched) < 20):
            project.save_hand_label(frame.id, item.mask(), by=by, source=fmt, geometry=item.geometry(fmt))
    return {"imported": 0 if dry_run else len(matched), "frames": [f.name for f, _ in matched],
            "unmatched": unmatched, "labels": label_counts}


# -------------------------------------------------------------------- export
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


def write_cvat_xml(path: str | os.PathLike, images: Iterable[tuple[str, np.ndarray]],
                   label: str = "caveline", shape: str = "mask", task_name: str = "clvit predictions") -> int:
    """Write masks as a CVAT for images 1.1 XML file; returns the number of shapes written.

    `images`: (image file name, mask HxW) pairs. `shape`: "mask" (CVAT brush masks, exact,
    CVAT >= 2.3) or "polygon" (outlines, editable in any CVAT version; holes are lost).
    Shapes are marked source="auto" so CVAT shows them as machine-made.
    """
    if shape not in ("mask", "polygon"):
        raise ClvitError(f"shape {shape!r}: expected 'mask' or 'polygon'")
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    meta = ET.SubElement(ET.SubElement(root, "meta"), "task")
    ET.SubElement(meta, "name").text = task_name
    ET.SubElement(meta, "mode").text = "annotation"
    size = ET.SubElement(meta, "size")
    label_el = ET.SubElement(ET.SubElement(meta, "labels"), "label")
    ET.SubElement(label_el, "name").text = label
    ET.SubElement(label_el, "type").text = shape
    written = count = 0
    for index, (name, mask) in enumerate(images):
        mask = (np.asarray(mask) > 0).astype(np.uint8)
        height, width = mask.shape
        image = ET.SubElement(root, "image", id=str(index), name=name, width=str(width), height=str(height))
        count += 1
        common = {"label": label, "source": "auto", "occluded": "0", "z_order": "0"}
        if shape == "polygon":
            for polygon in mask_to_polygons(mask):
                points = ";".join(f"{x:.2f},{y:.2f}" for x, y in polygon)
                ET.SubElement(image, "polygon", points=points, **common)
                written += 1
        elif mask.any():
            ys, xs = np.nonzero(mask)
            top, left, bottom, right = ys.min(), xs.min(), ys.max(), xs.max()
            runs = _run_lengths(mask[top:bottom + 1, left:right + 1].ravel())
            ET.SubElement(image, "mask", rle=", ".join(map(str, runs)), left=str(left), top=str(top),
                          width=str(right - left + 1), height=str(bottom - top + 1), **common)
            written += 1
    size.text = str(count)
    ET.indent(root)
    with atomic_open(path, "wb") as f:
        ET.ElementTree(root).write(f, encoding="utf-8", xml_declaration=True)
    return written


def _run_lengths(values: np.ndarray) -> list[int]:
    """Alternating run lengths of a 0/1 sequence, starting with a (possibly empty) run of 0s."""
    change = np.flatnonzero(np.diff(values)) + 1
    bounds = np.concatenate([[0], change, [len(values)]])
    runs = np.diff(bounds).tolist()
    return runs if values[0] == 0 else [0] + runs


def export_cvat(project, path: str | os.PathLike, statuses: Iterable[str] | None = None,
                shape: str = "mask", label: str = "caveline") -> dict:
    """Write the latest prediction of each frame (optionally only frames with `statuses`)
    as CVAT XML, for correction in CVAT; import the corrected file back with
    `import_hand_labels(..., fmt="cvat")`. Returns {"images", "shapes", "path"}."""
    statuses = list(statuses) if statuses else None
    pairs = []
    for frame in project.frames(status=statuses, order="name"):
        mask_path = project.prediction_mask_path(frame)
        if mask_path is not None:
            pairs.append((Path(frame.image).name, read_mask(mask_path)))
    if not pairs:
        raise ClvitError(f"{project.root}: no predicted frames to export (run 'clvit weak predict' first)")
    shapes = write_cvat_xml(path, pairs, label=label, shape=shape)
    return {"images": len(pairs), "shapes": shapes, "path": str(path)}


__all__ = ["FORMATS", "DEFAULT_LINE_WIDTH_PX", "ImageLabel", "render_caveline_mask", "validate_shapes",
           "mask_to_rle_shape", "read_labels", "read_cvat_xml", "read_coco_json", "read_labelme_json",
           "import_hand_labels", "mask_to_polygons", "write_cvat_xml", "export_cvat"]
