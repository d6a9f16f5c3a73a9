"""Hand labels in and predictions out, in the formats annotators already use.

- formats.cvat      "CVAT for images 1.1" XML: ``<polyline>`` (drawn with a width), ``<polygon>``
                    (filled), ``<mask>`` (brush masks) in; predictions out as masks or polygons
- formats.coco      COCO JSON: polygons (filled) and RLE, compressed or not
- formats.labelme   LabelMe JSON (a file per image, or a folder): ``linestrip`` / ``line`` (drawn
                    with a width), ``polygon`` / ``rectangle`` (filled)
- formats.shapes    the geometry every label is kept as, and `render_caveline_mask`, the one
                    place that turns shapes into pixels (the review app draws with it too)
- formats.labels    what a reader gives back: `ImageLabel` per image, `ImportReport` of the
                    shapes kept and skipped
- formats.importer  `read_labels` (any format) and `import_hand_labels` (into a project: names
                    matched to frames, each once; CVAT predictions left untouched are not hand
                    labels, deleted ones are corrections)
"""

from .coco import read_coco_json
from .cvat import export_cvat, read_cvat_xml, write_cvat_xml
from .importer import FORMATS, format_import, import_hand_labels, read_labels
from .labelme import read_labelme_json
from .labels import ImageLabel, ImportReport
from .shapes import DEFAULT_LINE_WIDTH_PX, mask_to_polygons, mask_to_rle_shape, render_caveline_mask, validate_shapes

__all__ = [
    "FORMATS",
    "DEFAULT_LINE_WIDTH_PX",
    "ImageLabel",
    "ImportReport",
    "render_caveline_mask",
    "validate_shapes",
    "mask_to_rle_shape",
    "read_labels",
    "read_cvat_xml",
    "read_coco_json",
    "read_labelme_json",
    "import_hand_labels",
    "format_import",
    "mask_to_polygons",
    "write_cvat_xml",
    "export_cvat",
]
