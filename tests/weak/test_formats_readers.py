"""The annotation readers field by field: what each kind of damage is called (the exact
message, naming file and place), what is kept, skipped and counted, on files written here."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clvit.errors import ClvitError
from clvit.weak import formats
from clvit.weak.formats.coco import read_coco_json
from clvit.weak.formats.cvat import read_cvat_xml
from clvit.weak.formats.labelme import read_labelme_json
from clvit.weak.formats.labels import ImageLabel, ImportReport, check_claimed_size, read_json

W, H = 8, 6
SQUARE = [1, 1, 4, 1, 4, 4, 1, 4]  # corners (1,1)..(4,4): the 3x3 pixels x, y in 1..3


def write(path, doc):
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
    return path


def message(call, *args, **kw) -> str:
    with pytest.raises(ClvitError) as e:
        call(*args, **kw)
    return str(e.value)


# -------------------------------------------------------------------- labels.py
def test_read_json_errors_name_the_file(tmp_path):
    assert message(read_json, tmp_path / "none.json") == f"{tmp_path / 'none.json'}: no such file"
    assert message(read_json, tmp_path) == f"{tmp_path}: cannot read (Is a directory)"
    bad = write(tmp_path / "bad.json", "{")
    assert message(read_json, bad).startswith(f"{bad}: not valid JSON (Expecting property name")
    deep = write(tmp_path / "deep.json", "[" * 100_000 + "]" * 100_000)
    assert message(read_json, deep) == f"{deep}: JSON nested too deeply"
    (tmp_path / "bom.json").write_bytes(b"\xef\xbb\xbf[1]")
    assert read_json(tmp_path / "bom.json") == [1]


def test_claimed_size_against_the_frame():
    check_claimed_size("f.json", "a.png", 8, 6, lambda name: (8, 6))
    check_claimed_size("f.json", "a.png", 8, 6, lambda name: None)  # no frame of that name
    got = message(check_claimed_size, "f.json", "a.png", 8, 6, lambda name: [6, 8])
    assert got == "f.json: image 'a.png' is 8x6 in the file but the frame it matches is 6x8"
    assert message(check_claimed_size, "f.json", "a.png", 0, 6).startswith("f.json: image 'a.png'")


def test_image_label_mask_geometry_and_machine_made():
    shapes = [{"type": "polygon", "points": [[1, 1], [4, 1], [4, 4], [1, 4]]}]
    label = ImageLabel("a.png", W, H, shapes, ["caveline"])
    mask = label.mask()
    want = np.zeros((H, W), np.uint8)
    want[1:4, 1:4] = 1
    assert mask.dtype == np.uint8 and np.array_equal(mask, want)
    assert label.geometry("coco") == {"source": "coco", "width": W, "height": H, "shapes": shapes}
    assert message(ImageLabel("old.png", None, None, shapes, ["x"]).mask) == "old.png: the file gives no image size"
    assert message(ImageLabel("old.png", W, None, shapes, ["x"]).mask) == "old.png: the file gives no image size"
    assert not label.machine_made  # no sources at all: not known to be a machine's
    assert ImageLabel("a", W, H, shapes * 2, ["x", "x"], sources=["auto", "auto"]).machine_made
    assert not ImageLabel("a", W, H, shapes * 2, ["x", "x"], sources=["auto", "manual"]).machine_made


def test_import_report_counts_kept_and_skipped_by_kind_and_label():
    report = ImportReport()
    report.keep("caveline")
    report.keep("caveline")
    report.skip("point", "knot")
    report.skip("point", "caveline")
    assert report.skipped == {"point": 2} and report.labels_seen == {"caveline": 3, "knot": 1}


# -------------------------------------------------------------------- COCO
def coco(annotations, images=None, categories=None):
    doc = {"images": images or [{"id": 1, "file_name": "a.png", "width": W, "height": H}], "annotations": annotations}
    if categories is not False:
        doc["categories"] = categories or [{"id": 7, "name": "caveline"}, {"id": 8, "name": "arrow"}]
    return doc


def test_coco_keeps_kinds_and_labels_and_filters_by_category(tmp_path):
    path = write(
        tmp_path / "c.json",
        coco(
            [
                {"id": 1, "image_id": 1, "category_id": 7, "segmentation": [SQUARE]},
                {"id": 2, "image_id": 1, "category_id": 8, "segmentation": [[5, 0, 8, 0, 8, 2]]},
                {"id": 3, "image_id": 1, "category_id": 7, "segmentation": [], "bbox": [0, 0, 2, 2]},
                {"id": 4, "image_id": 1, "category_id": 99, "segmentation": {"size": [H, W], "counts": [47, 1]}},
            ]
        ),
    )
    report = ImportReport()
    [item] = read_coco_json(path, report=report)
    assert (item.name, item.width, item.height) == ("a.png", W, H)
    assert item.labels == ["caveline", "arrow", ""] and item.kinds == ["polygon", "polygon", "rle"]
    assert report.skipped == {"box": 1} and report.labels_seen == {"caveline": 2, "arrow": 1, "": 1}
    mask = item.mask()
    assert mask[1:4, 1:4].all() and mask[5, 7] == 1 and mask[0, 0] == 0  # rle: pixel 47 = the last
    report = ImportReport()
    [only] = read_coco_json(path, labels={"arrow"}, report=report)
    assert only.labels == ["arrow"] and report.skipped == {"polygon": 1, "box": 1, "rle": 1}


def test_coco_ids_may_be_strings_but_not_booleans(tmp_path):
    doc = coco(
        [{"id": "x", "image_id": "img", "category_id": "cat", "segmentation": [SQUARE]}],
        images=[{"id": "img", "file_name": "s.png", "width": W, "height": H}],
        categories=[{"id": "cat", "name": "caveline"}, {"id": True, "name": "bogus"}, {"name": "no id"}, 5],
    )
    [item] = read_coco_json(write(tmp_path / "s.json", doc))
    assert item.name == "s.png" and item.labels == ["caveline"]
    doc = coco(
        [{"id": 1, "image_id": 1, "category_id": True, "segmentation": [SQUARE]}],
        categories=[{"id": 1, "name": "caveline"}],
    )
    [item] = read_coco_json(write(tmp_path / "b.json", doc))
    assert item.labels == [""]  # True is no category id (though True == 1)


@pytest.mark.parametrize(
    "doc,problem",
    [
        ([], "not COCO JSON (expected an object with 'images' and 'annotations' lists)"),
        ({"images": [], "annotations": {}}, "not COCO JSON (expected an object with 'images' and 'annotations' lists)"),
        ({"images": {}, "annotations": []}, "not COCO JSON (expected an object with 'images' and 'annotations' lists)"),
        ({"images": [], "annotations": [], "categories": {}}, "'categories' must be a list"),
        (
            coco([], images=[{"id": 1, "file_name": "a.png", "width": W}]),
            "every image needs id, file_name, width and height",
        ),
        (
            coco([], images=[{"id": 1, "file_name": "a.png", "width": "w", "height": H}]),
            "every image needs id, file_name, width and height",
        ),
        (
            coco([], images=[{"id": 1.5, "file_name": "a.png", "width": W, "height": H}]),
            "image id 1.5 is not a number or a string",
        ),
        (
            coco([], images=[{"id": 1, "file_name": "a.png", "width": W, "height": H}] * 2),
            "image id 1 appears more than once",
        ),
        (
            coco([{"id": 5, "image_id": 2, "segmentation": [SQUARE]}]),
            "annotation 5: image_id does not name an image of the file",
        ),
        (
            coco([{"id": 5, "image_id": True, "segmentation": [SQUARE]}]),
            "annotation 5: image_id does not name an image of the file",
        ),
        (coco([7]), "annotation: image_id does not name an image of the file"),
        (
            coco([{"id": 5, "image_id": 1, "segmentation": [[1, 1, 4, 1]]}]),
            "annotation 5: a polygon needs at least 3 points as [x1, y1, x2, y2, ...]",
        ),
        (
            coco([{"id": 5, "image_id": 1, "segmentation": [SQUARE + [2]]}]),
            "annotation 5: a polygon needs at least 3 points as [x1, y1, x2, y2, ...]",
        ),
        (
            coco([{"id": 5, "image_id": 1, "segmentation": ["1,1"]}]),
            "annotation 5: a polygon needs at least 3 points as [x1, y1, x2, y2, ...]",
        ),
        (
            coco([{"id": 5, "image_id": 1, "segmentation": {"counts": [48]}}]),
            "annotation 5: segmentation must be a list of polygons or an RLE object",
        ),
        (
            coco([{"id": 5, "image_id": 1, "segmentation": {"size": [H, W]}}]),
            "annotation 5: segmentation must be a list of polygons or an RLE object",
        ),
        (
            coco([{"id": 5, "image_id": 1, "segmentation": {"size": [W, H], "counts": [48]}}]),
            f"annotation 5[0]: size must be [{H}, {W}]",
        ),
    ],
)
def test_coco_damage_is_named(tmp_path, doc, problem):
    path = write(tmp_path / "c.json", doc)
    assert message(read_coco_json, path) == f"{path}: {problem}"


def test_coco_a_polygon_of_exactly_three_points_is_read(tmp_path):
    [item] = read_coco_json(
        write(tmp_path / "c.json", coco([{"id": 1, "image_id": 1, "segmentation": [[0, 0, 8, 0, 0, 6]]}]))
    )
    assert item.shapes[0]["points"] == [[0.0, 0.0], [8.0, 0.0], [0.0, 6.0]] and item.kinds == ["polygon"]


# -------------------------------------------------------------------- LabelMe
def labelme(shapes, **kw):
    return {"imagePath": "a.png", "imageWidth": W, "imageHeight": H, "shapes": shapes, **kw}


def test_labelme_rectangle_line_default_polygon_and_what_is_skipped(tmp_path):
    path = write(
        tmp_path / "a.json",
        labelme(
            [
                {"label": "caveline", "shape_type": "rectangle", "points": [[1, 1], [4, 3]]},
                {"label": "caveline", "shape_type": "line", "points": [[0, 5.5], [8, 5.5]]},
                {"label": "caveline", "points": [[5, 0], [8, 0], [8, 3]]},  # old file: no shape_type
                {"label": "caveline", "shape_type": None, "points": [[5, 0], [8, 0], [8, 3]]},
                {"label": "__ignore__", "shape_type": "polygon", "points": [[0, 0], [8, 0], [8, 6]]},
                {"label": "caveline", "shape_type": "circle", "points": [[2, 2], [3, 3]]},
                {"shape_type": "point", "points": [[2, 2]]},
            ]
        ),
    )
    report = ImportReport()
    [item] = read_labelme_json(path, width_px=1, report=report)
    assert item.kinds == ["rectangle", "line", "polygon", "polygon"] and item.labels == ["caveline"] * 4
    assert item.shapes[0]["points"] == [[1.0, 1.0], [4.0, 1.0], [4.0, 3.0], [1.0, 3.0]]
    assert item.shapes[1]["type"] == "polyline" and item.shapes[1]["width_px"] == 1.0
    assert item.shapes[2]["type"] == "polygon" and "width_px" not in item.shapes[2]
    assert report.skipped == {"__ignore__": 1, "circle": 1, "point": 1}
    assert report.labels_seen == {"caveline": 5, "__ignore__": 1, "": 1}
    mask = item.mask()
    assert mask[1:3, 1:4].all() and mask[3, 2] == 0  # the rectangle: rows 1-2, columns 1-3
    assert mask[5].all() and mask[4, 0] == 0  # the 1 px line through the centres of row 5


def test_labelme_label_filter_and_a_file_with_nothing_kept(tmp_path):
    path = write(
        tmp_path / "a.json", labelme([{"label": "arrow", "shape_type": "polygon", "points": [[0, 0], [8, 0], [8, 6]]}])
    )
    report = ImportReport()
    assert read_labelme_json(path, labels={"caveline"}, report=report) == []
    assert report.skipped == {"polygon": 1}


@pytest.mark.parametrize(
    "doc,problem",
    [
        ([], "not LabelMe JSON (expected an object with a 'shapes' list)"),
        ({"imagePath": "a.png", "shapes": {}}, "not LabelMe JSON (expected an object with a 'shapes' list)"),
        ({"shapes": []}, "needs imagePath, and integer imageWidth and imageHeight (or neither)"),
        (labelme([], imageWidth=None), "needs imagePath, and integer imageWidth and imageHeight (or neither)"),
        (labelme([], imageHeight=None), "needs imagePath, and integer imageWidth and imageHeight (or neither)"),
        (labelme([], imageHeight="tall"), "needs imagePath, and integer imageWidth and imageHeight (or neither)"),
        (labelme([3]), "shapes[0] is not an object"),
        (labelme([{"shape_type": "rectangle", "points": [[1, 1]]}]), "shapes[0]: a rectangle needs 2 corner points"),
        (labelme([{"shape_type": "rectangle", "points": "ab"}]), "shapes[0]: a rectangle needs 2 corner points"),
        (
            labelme([{"shape_type": "rectangle", "points": [[1, 1], [2]]}]),
            "shapes[0]: a rectangle needs 2 [x, y] corner points",
        ),
        (
            labelme([{"shape_type": "rectangle", "points": [1, 2]}]),
            "shapes[0]: a rectangle needs 2 [x, y] corner points",
        ),
    ],
)
def test_labelme_damage_is_named(tmp_path, doc, problem):
    path = write(tmp_path / "a.json", doc)
    assert message(read_labelme_json, path) == f"{path}: {problem}"


def test_labelme_folder_is_read_in_name_order_and_an_empty_one_is_refused(tmp_path):
    for name in ("b", "a"):
        write(
            tmp_path / f"{name}.json",
            labelme([{"shape_type": "polygon", "points": [[0, 0], [8, 0], [8, 6]]}], imagePath=f"{name}.png"),
        )
    assert [i.name for i in read_labelme_json(tmp_path)] == ["a.png", "b.png"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert message(read_labelme_json, empty) == f"{empty}: no LabelMe .json files in this folder"


def test_labelme_size_is_optional_and_checked_when_given(tmp_path):
    shapes = [{"shape_type": "polygon", "points": [[0, 0], [8, 0], [8, 6]]}]
    [old] = read_labelme_json(write(tmp_path / "old.json", {"imagePath": "a.png", "shapes": shapes}))
    assert (old.width, old.height) == (None, None)
    path = write(tmp_path / "a.json", labelme(shapes))
    got = message(read_labelme_json, path, frame_size=lambda name: (W + 1, H))
    assert got == f"{path}: image 'a.png' is {W}x{H} in the file but the frame it matches is {W + 1}x{H}"
    far = write(tmp_path / "far.json", labelme([{"shape_type": "polygon", "points": [[0, 0], [1000, 0], [8, 6]]}]))
    assert message(read_labelme_json, far).startswith(f"{far}[0]: bad point [1000, 0]")


# -------------------------------------------------------------------- CVAT
def cvat(body: str) -> str:
    return f"<annotations><version>1.1</version>{body}</annotations>"


def test_cvat_sources_empty_images_and_skipped_tags(tmp_path):
    path = write(
        tmp_path / "a.xml",
        cvat(
            f'<image id="0" name="a.png" width="{W}" height="{H}">'
            '<polygon label="caveline" source="auto" points="1,1;4,1;4,4;1,4"/>'
            '<polyline label="caveline" points="0,5.5;8,5.5"/>'
            '<points label="knot" points="2,2"/>'
            '<box label="caveline" xtl="0" ytl="0" xbr="2" ybr="2"/>'
            "</image>"
            f'<image id="1" name="b.png" width="{W}" height="{H}"><tag label="x"/></image>'
        ),
    )
    report = ImportReport()
    [item] = read_cvat_xml(path, width_px=1, report=report)
    assert item.sources == ["auto", "manual"] and item.kinds == ["polygon", "polyline"]
    assert item.shapes[1]["width_px"] == 1.0 and not item.machine_made
    assert report.empty_images == ["b.png"] and report.skipped == {"points": 1, "box": 1, "tag": 1}
    assert report.labels_seen == {"caveline": 3, "knot": 1, "x": 1}


@pytest.mark.parametrize(
    "body,problem",
    [
        ('<image id="3" width="8" height="6"/>', "<image id='3'> has no name attribute (the image file name)"),
        ('<image name="a.png" width="8"/>', "<image name='a.png'> needs integer width and height"),
        (
            '<image name="a.png" width="8" height="6"><polygon label="c" points="1,1;2"/></image>',
            "image 'a.png', <polygon label='c'>: points '1,1;2' are not 'x,y;x,y;...' pairs",
        ),
        (
            '<image name="a.png" width="8" height="6"><polygon label="c" points="1,1;a,2;3,3"/></image>',
            "image 'a.png', <polygon label='c'>: points '1,1;a,2;3,3' are not 'x,y;x,y;...' numbers",
        ),
        (
            '<image name="a.png" width="8" height="6"><polyline label="c" points="1,1;2,2">'
            '<attribute name="width_px">wide</attribute></polyline></image>',
            "image 'a.png', <polyline label='c'>: attribute width_px = 'wide' is not a number",
        ),
        (
            '<image name="a.png" width="8" height="6"><mask label="c" rle="1,1" left="0" top="0" width="2"/></image>',
            "image 'a.png', <mask label='c'>: needs integer rle, left, top, width, height",
        ),
        (
            '<image name="a.png" width="8" height="6"><mask label="c" rle="2" left="7" top="0" width="2" height="1"/></image>',
            "image 'a.png', <mask label='c'>: box 2x1+7+0 does not fit the 8x6 image",
        ),
        (
            '<image name="a.png" width="8" height="6"><mask label="c" rle="1" left="0" top="5" width="1" height="2"/></image>',
            "image 'a.png', <mask label='c'>: box 1x2+0+5 does not fit the 8x6 image",
        ),
        (
            '<image name="a.png" width="8" height="6"><mask label="c" rle="" left="-1" top="0" width="1" height="1"/></image>',
            "image 'a.png', <mask label='c'>: box 1x1+-1+0 does not fit the 8x6 image",
        ),
        (
            '<image name="a.png" width="8" height="6"><mask label="c" rle="1" left="0" top="0" width="0" height="1"/></image>',
            "image 'a.png', <mask label='c'>: box 0x1+0+0 does not fit the 8x6 image",
        ),
        (
            '<image name="a.png" width="8" height="6"><mask label="c" rle="3,-1" left="0" top="0" width="2" height="1"/></image>',
            "image 'a.png', <mask label='c'>: a run length is negative",
        ),  # not "add up to 2, expected 2"
        (
            '<image name="a.png" width="8" height="6"><mask label="c" rle="1,2" left="0" top="0" width="2" height="2"/></image>',
            "image 'a.png', <mask label='c'>: run lengths add up to 3, expected 4 (= 2x2)",
        ),
    ],
)
def test_cvat_damage_is_named(tmp_path, body, problem):
    path = write(tmp_path / "a.xml", cvat(body))
    assert message(read_cvat_xml, path) == f"{path}: {problem}"


def test_cvat_files_that_are_not_cvat_for_images(tmp_path):
    assert message(read_cvat_xml, write(tmp_path / "r.xml", "<root/>")) == (
        f"{tmp_path / 'r.xml'}: not CVAT XML (root element <root>, expected <annotations>)"
    )
    video = write(tmp_path / "v.xml", "<annotations><track id='0'/></annotations>")
    assert (
        message(read_cvat_xml, video)
        == f"{video}: this is 'CVAT for video' XML; export the task as 'CVAT for images 1.1'"
    )
    assert message(read_cvat_xml, tmp_path).startswith(f"{tmp_path}: cannot read (")
    assert message(read_cvat_xml, write(tmp_path / "x.xml", "<a>")).startswith(f"{tmp_path / 'x.xml'}: not valid XML (")


def test_cvat_mask_runs_fill_the_box_row_by_row(tmp_path):
    # box 3x2 at (4, 2): runs 0 off, 2 on, 3 off, 1 on -> row 2: 1 1 0, row 3: 0 0 1
    path = write(
        tmp_path / "m.xml",
        cvat(
            f'<image name="a.png" width="{W}" height="{H}"><mask label="c" rle="0, 2, 3, 1" left="4" top="2" width="3" height="2"/></image>'
        ),
    )
    [item] = read_cvat_xml(path)
    want = np.zeros((H, W), np.uint8)
    want[2, 4:6] = 1
    want[3, 6] = 1
    assert np.array_equal(item.mask(), want) and item.kinds == ["mask"]


def test_cvat_width_attribute_named_width_is_read_too(tmp_path):
    path = write(
        tmp_path / "w.xml",
        cvat(
            f'<image name="a.png" width="{W}" height="{H}"><polyline label="c" points="0,3;8,3">'
            '<attribute name="colour">red</attribute><attribute name="width">4</attribute></polyline></image>'
        ),
    )
    [item] = read_cvat_xml(path, width_px=1)
    assert item.shapes[0]["width_px"] == 4.0
    assert item.mask()[:, 4].nonzero()[0].tolist() == [1, 2, 3, 4]  # centres 0.5 and 1.5 px from y = 3


def test_cvat_shapes_without_label_or_points_and_boxes_at_the_image_edges(tmp_path):
    path = write(
        tmp_path / "e.xml",
        cvat(
            f'<image name="a.png" width="{W}" height="{H}"><polygon points="0,0;8,0;8,6"/>'
            # a 1x1 box in the top-left corner and a 2x2 box in the bottom-right corner, both filled
            '<mask label="c" rle="0, 1" left="0" top="0" width="1" height="1"/>'
            f'<mask label="c" rle="0, 4" left="{W - 2}" top="{H - 2}" width="2" height="2"/></image>'
        ),
    )
    report = ImportReport()
    [item] = read_cvat_xml(path, report=report)
    assert item.labels == ["", "c", "c"] and report.labels_seen == {"": 1, "c": 2}
    mask = formats.render_caveline_mask(item.shapes[1:], W, H)
    assert mask.sum() == 5 and mask[0, 0] == 1 and mask[H - 2 :, W - 2 :].all()
    no_points = write(
        tmp_path / "p.xml", cvat(f'<image name="a.png" width="{W}" height="{H}"><polygon label="c"/></image>')
    )
    assert (
        message(read_cvat_xml, no_points) == f"{no_points}: a.png[0]: points must be a list of 3 to 20000 [x, y] pairs"
    )
    no_rle = write(
        tmp_path / "r.xml",
        cvat(
            f'<image name="a.png" width="{W}" height="{H}"><mask label="c" left="0" top="0" width="1" height="1"/></image>'
        ),
    )
    assert message(read_cvat_xml, no_rle) == (
        f"{no_rle}: image 'a.png', <mask label='c'>: run lengths add up to 0, expected 1 (= 1x1)"
    )
    long = "1,1;" * 10 + "x,2"  # 43 characters: the message shows 40
    bad = write(
        tmp_path / "l.xml",
        cvat(f'<image name="a.png" width="{W}" height="{H}"><polygon label="c" points="{long}"/></image>'),
    )
    assert message(read_cvat_xml, bad) == (
        f"{bad}: image 'a.png', <polygon label='c'>: points {long[:40]!r} are not 'x,y;x,y;...' numbers"
    )
    pairs = "1,1;" * 10 + "2"
    bad = write(
        tmp_path / "q.xml",
        cvat(f'<image name="a.png" width="{W}" height="{H}"><polygon label="c" points="{pairs}"/></image>'),
    )
    assert message(read_cvat_xml, bad).endswith(f"points {pairs[:40]!r} are not 'x,y;x,y;...' pairs")


def test_cvat_files_without_images_and_with_tracks_beside_images(tmp_path):
    assert read_cvat_xml(write(tmp_path / "n.xml", cvat(""))) == []
    both = write(
        tmp_path / "b.xml",
        cvat(
            f'<track id="0" label="c"/><image name="a.png" width="{W}" height="{H}"><polygon label="c" points="0,0;8,0;8,6"/></image>'
        ),
    )
    assert [i.name for i in read_cvat_xml(both)] == ["a.png"]


def test_coco_category_without_name_and_the_frame_size_check(tmp_path):
    doc = coco([{"id": 1, "image_id": 1, "category_id": 9, "segmentation": [SQUARE]}], categories=[{"id": 9}])
    path = write(tmp_path / "c.json", doc)
    assert read_coco_json(path)[0].labels == [""]
    assert message(read_coco_json, path, frame_size=lambda name: (W, H + 1)) == (
        f"{path}: image 'a.png' is {W}x{H} in the file but the frame it matches is {W}x{H + 1}"
    )
