"""CVAT "CVAT for images 1.1" XML: hand labels in, predictions out.

In: ``<polyline>`` (drawn with a width), ``<polygon>`` (filled), ``<mask>`` (CVAT's
run-length brush masks). Out: each frame's predicted mask as brush masks or polygons, so a
team can correct the predictions in CVAT and bring the corrections back with `read_cvat_xml`.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ...errors import ClvitError
from ...io import atomic_open, read_mask
from .labels import ImageLabel, ImportReport, check_claimed_size
from .shapes import DEFAULT_LINE_WIDTH_PX, mask_to_polygons, mask_to_rle_shape, validate_shapes

SHAPE_TAGS = ("polyline", "polygon", "mask")
EXPORT_KEY = "cvat_export"  # project config: frame name -> shapes `export_cvat` wrote for it


# -------------------------------------------------------------------- in
def read_cvat_xml(
    path: str | os.PathLike,
    width_px: float = DEFAULT_LINE_WIDTH_PX,
    labels: set[str] | None = None,
    report: ImportReport | None = None,
    frame_size=None,
) -> list[ImageLabel]:
    """CVAT for images 1.1 XML: polylines (width: a numeric "width_px" or "width" attribute
    on the shape, else `width_px`), polygons, and masks. Each shape's `source` ("auto": made
    by a machine and not edited since; CVAT turns an edited one "semi-auto") is kept in
    `ImageLabel.sources`; images without a kept shape go to `report.empty_images`. Each
    image's size is checked (`check_claimed_size`, with `frame_size`) before its masks are
    drawn."""
    path = Path(path)
    report = ImportReport() if report is None else report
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
        if not name:
            raise ClvitError(f"{path}: <image id={image.get('id')!r}> has no name attribute (the image file name)")
        try:
            width, height = int(image.get("width")), int(image.get("height"))
        except (TypeError, ValueError):
            raise ClvitError(f"{path}: <image name={name!r}> needs integer width and height") from None
        check_claimed_size(str(path), name, width, height, frame_size)
        shapes, shape_labels, kinds, sources = [], [], [], []
        for el in image:
            label = el.get("label", "")
            if el.tag not in SHAPE_TAGS or (labels is not None and label not in labels):
                report.skip(el.tag, label)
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
            kinds.append(el.tag)
            sources.append(el.get("source", "manual"))
            report.keep(label)
        if shapes:
            out.append(
                ImageLabel(
                    name,
                    width,
                    height,
                    validate_shapes(shapes, width, height, f"{path}: {name}"),
                    shape_labels,
                    kinds,
                    sources,
                )
            )
        else:
            report.empty_images.append(name)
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
                raise ClvitError(
                    f"{at}: attribute {attribute.get('name')} = {attribute.text!r} is not a number"
                ) from None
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
    if any(r < 0 for r in runs):
        raise ClvitError(f"{at}: a run length is negative")
    if sum(runs) != box_w * box_h:
        raise ClvitError(f"{at}: run lengths add up to {sum(runs)}, expected {box_w * box_h} (= {box_w}x{box_h})")
    values = np.repeat(np.arange(len(runs)) % 2, runs).astype(np.uint8)
    mask = np.zeros((height, width), np.uint8)
    mask[top : top + box_h, left : left + box_w] = values.reshape(box_h, box_w)
    return mask_to_rle_shape(mask)


# -------------------------------------------------------------------- out
def write_cvat_xml(
    path: str | os.PathLike,
    images: Iterable[tuple[str, np.ndarray]],
    label: str = "caveline",
    shape: str = "mask",
    task_name: str = "clvit predictions",
) -> list[int]:
    """Write masks as a CVAT for images 1.1 XML file; returns the number of shapes written
    for each image.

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
    written: list[int] = []
    for index, (name, mask) in enumerate(images):
        mask = (np.asarray(mask) > 0).astype(np.uint8)
        height, width = mask.shape
        image = ET.SubElement(root, "image", id=str(index), name=name, width=str(width), height=str(height))
        written.append(0)
        common = {"label": label, "source": "auto", "occluded": "0", "z_order": "0"}
        if shape == "polygon":
            for polygon in mask_to_polygons(mask):
                points = ";".join(f"{x:.2f},{y:.2f}" for x, y in polygon)
                ET.SubElement(image, "polygon", points=points, **common)
                written[-1] += 1
        elif mask.any():
            ys, xs = np.nonzero(mask)
            top, left, bottom, right = ys.min(), xs.min(), ys.max(), xs.max()
            runs = _run_lengths(mask[top : bottom + 1, left : right + 1].ravel())
            ET.SubElement(
                image,
                "mask",
                rle=", ".join(map(str, runs)),
                left=str(left),
                top=str(top),
                width=str(right - left + 1),
                height=str(bottom - top + 1),
                **common,
            )
            written[-1] += 1
    size.text = str(len(written))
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


def export_cvat(
    project,
    path: str | os.PathLike,
    statuses: Iterable[str] | None = None,
    shape: str = "mask",
    label: str = "caveline",
) -> dict:
    """Write the latest prediction of each frame (optionally only frames with `statuses`)
    as CVAT XML, for correction in CVAT; import the corrected file back with
    `clvit.weak.formats.import_hand_labels(..., fmt="cvat")`. Returns {"images", "shapes", "path"}."""
    statuses = list(statuses) if statuses else None
    pairs = []
    for frame in project.frames(status=statuses, order="name"):
        mask_path = project.prediction_mask_path(frame)
        if mask_path is not None:
            pairs.append((frame, read_mask(mask_path)))
    if not pairs:
        raise ClvitError(f"{project.root}: no predicted frames to export (run 'clvit weak predict' first)")
    written = write_cvat_xml(path, [(Path(frame.image).name, mask) for frame, mask in pairs], label=label, shape=shape)
    # Remembered so an import can tell a prediction the annotator deleted (an image with no
    # shape left) from one never exported.
    exported = {**project.config.get(EXPORT_KEY, {}), **{f.name: n for (f, _), n in zip(pairs, written, strict=True)}}
    project.set_config(**{EXPORT_KEY: exported})
    return {"images": len(pairs), "shapes": sum(written), "path": str(path)}
