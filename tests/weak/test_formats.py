"""Annotation formats: each import from a small file written here, pixels checked by hand;
CVAT export round-trips through the importer; bad files give one `error:` line and exit 2."""

import json
import subprocess
import sys

import numpy as np
import pytest

from clvit.cli import main
from clvit.errors import ClvitError
from clvit.io import write_image
from clvit.weak import formats
from clvit.weak.project import Project

W, H = 64, 48


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


# -------------------------------------------------------------------- rendering
def test_polyline_width_is_the_band_of_pixel_centres_within_half_width():
    # Horizontal line through the centres of row 20 (y = 20.5), 5 px wide -> rows 18..22.
    mask = formats.render_caveline_mask(
        [{"type": "polyline", "points": [[10.5, 20.5], [50.5, 20.5]], "width_px": 5}], W, H
    )
    assert mask.dtype == np.uint8 and mask.shape == (H, W)
    assert mask[:, 30].nonzero()[0].tolist() == [18, 19, 20, 21, 22]
    # Round caps: 2 px past the end point along the line, not 3.
    assert mask[20, 52] == 1 and mask[20, 53] == 0 and mask[20, 8] == 1 and mask[20, 7] == 0
    # A diagonal is as wide (measured perpendicular to it) as a horizontal line.
    diag = formats.render_caveline_mask(
        [{"type": "polyline", "points": [[5.5, 5.5], [40.5, 40.5]], "width_px": 5}], W, H
    )
    assert diag[20, 20] and diag[20, 23] and not diag[20, 24]  # 3 px across = 2.1 px from the line
    both = formats.render_caveline_mask(
        [
            {"type": "polyline", "points": [[10.5, 20.5], [50.5, 20.5]], "width_px": 5},
            {"type": "polyline", "points": [[5.5, 5.5], [40.5, 40.5]], "width_px": 5},
        ],
        W,
        H,
    )
    assert np.array_equal(both, mask | diag)  # strokes drawn in one go = their union


@pytest.mark.parametrize(
    "width_px, rows, pixels",
    [
        # A line along the boundary y = 20 between rows 19 and 20: centres lie 0.5, 1.5, ... from it,
        # so W = 2 keeps rows 19, 20 and W = 4 rows 18..21 - exactly W rows. x from 10 to 50: the
        # columns 10..49 have their centre beside the segment; past each end a round cap:
        # W = 2: column 9 (0.5 px off, rows with dy <= sqrt(1 - 0.25) = 0.87: 2 rows), none beyond;
        # W = 4: column 9 (dy <= sqrt(4 - 0.25) = 1.94: 4 rows), column 8 (dy <= sqrt(4 - 2.25) = 1.32: 2 rows).
        (2, [19, 20], 40 * 2 + 2 * 2),
        (4, [18, 19, 20, 21], 40 * 4 + 2 * (4 + 2)),
    ],
)
def test_even_width_polyline_covers_exactly_width_rows(width_px, rows, pixels):
    mask = formats.render_caveline_mask(
        [{"type": "polyline", "points": [[10, 20], [50, 20]], "width_px": width_px}], W, H
    )
    assert mask[:, 30].nonzero()[0].tolist() == rows
    assert mask.sum() == pixels
    # Off the pixel grid: y = 20.25 with W = 2 keeps the centres 19.5 (0.75 away) and 20.5 (0.25 away).
    off = formats.render_caveline_mask(
        [{"type": "polyline", "points": [[10, 20.25], [50, 20.25]], "width_px": 2}], W, H
    )
    assert off[:, 30].nonzero()[0].tolist() == [19, 20]


def test_one_point_polyline_is_a_dot_and_erase_clears():
    dot = {"type": "polyline", "points": [[20.5, 20.5]], "width_px": 7}
    mask = formats.render_caveline_mask([dot], W, H)
    assert mask[20, 17] == 1 and mask[20, 23] == 1 and mask[20, 24] == 0 and mask[17, 17] == 0  # radius 3.5
    base = np.ones((H, W), np.uint8)
    erased = formats.render_caveline_mask([{**dot, "erase": True}], W, H, base=base)
    assert erased[20, 20] == 0 and erased[0, 0] == 1 and erased.sum() == W * H - mask.sum()


def test_polygon_fills_the_pixels_inside():
    mask = formats.render_caveline_mask([{"type": "polygon", "points": [[10, 10], [20, 10], [20, 20], [10, 20]]}], W, H)
    ys, xs = mask.nonzero()
    assert (xs.min(), xs.max(), ys.min(), ys.max(), mask.sum()) == (10, 19, 10, 19, 100)


def test_validate_shapes_refuses_bad_input():
    with pytest.raises(ClvitError, match="type"):
        formats.validate_shapes([{"type": "circle"}], W, H)
    with pytest.raises(ClvitError, match="bad point"):
        formats.validate_shapes([{"type": "polyline", "points": [[1, float("nan")]]}], W, H)
    with pytest.raises(ClvitError, match="width_px"):
        formats.validate_shapes([{"type": "polyline", "points": [[1, 1]], "width_px": 1e6}], W, H)
    with pytest.raises(ClvitError, match="3 to"):
        formats.validate_shapes([{"type": "polygon", "points": [[1, 1], [2, 2]]}], W, H)


# -------------------------------------------------------------------- CVAT
CVAT_XML = """<?xml version="1.0" encoding="utf-8"?>
<annotations>
  <version>1.1</version>
  <meta><task><name>t</name></task></meta>
  <image id="0" name="clip/frame_a.png" width="64" height="48">
    <polyline label="caveline" source="manual" occluded="0" points="10.5,20.5;50.5,20.5" z_order="0"/>
    <polygon label="caveline" source="manual" occluded="0" points="30,30;40,30;40,40;30,40" z_order="0"/>
    <polyline label="arrow" source="manual" occluded="0" points="0.5,0.5;5.5,0.5" z_order="0"/>
  </image>
  <image id="1" name="frame_b.png" width="64" height="48">
    <polyline label="caveline" points="5.5,5.5;5.5,40.5">
      <attribute name="width_px">3</attribute>
    </polyline>
    <mask label="caveline" rle="1, 2, 3, 2" left="50" top="10" width="4" height="2" source="manual" z_order="0"/>
  </image>
  <image id="2" name="frame_c.png" width="64" height="48"></image>
</annotations>
"""


def test_cvat_polyline_polygon_mask_and_label_filter(tmp_path):
    items = formats.read_labels(_write(tmp_path / "a.xml", CVAT_XML), "cvat", width_px=5, labels=["caveline"])
    assert [i.name for i in items] == ["clip/frame_a.png", "frame_b.png"]  # frame_c has no shapes
    a, b = items[0].mask(), items[1].mask()
    assert a[:, 25].nonzero()[0].tolist() == [18, 19, 20, 21, 22]  # polyline, 5 px
    assert a[30:40, 30:40].all() and a[29, 35] == 0 and a[40, 35] == 0  # polygon filled
    assert a[0, 3] == 0  # "arrow" filtered out
    assert b[20, 4:7].tolist() == [1, 1, 1] and b[20, 3] == 0 and b[20, 7] == 0  # width from the attribute
    # CVAT mask: 4x2 box at (50, 10), runs 1 off, 2 on, 3 off, 2 on (row-major).
    assert b[10, 50:54].tolist() == [0, 1, 1, 0] and b[11, 50:54].tolist() == [0, 0, 1, 1]
    assert items[0].geometry("cvat")["shapes"][0]["width_px"] == 5.0
    everything = formats.read_labels(tmp_path / "a.xml", "cvat")
    assert everything[0].mask()[0, 3] == 1 and "arrow" in everything[0].labels


def test_cvat_export_round_trips_through_the_importer(tmp_path):
    # Thin diagonal lines (staircase edges, 8-connected corners), a dot, and an empty mask.
    masks = [
        formats.render_caveline_mask(
            [{"type": "polyline", "points": [[1.3, 4.2], [30.7, 40.1], [62.2, 9.9]], "width_px": 2}], W, H
        ),
        formats.render_caveline_mask(
            [
                {"type": "polyline", "points": [[3, 45], [60, 2]], "width_px": 5},
                {"type": "polyline", "points": [[50.5, 40.5]], "width_px": 4},
            ],
            W,
            H,
        ),
        np.zeros((H, W), np.uint8),
    ]
    for shape in ("mask", "polygon"):
        out = tmp_path / f"pred_{shape}.xml"
        n = formats.write_cvat_xml(out, [(f"f{k}.png", m) for k, m in enumerate(masks)], shape=shape)
        assert n[0] >= 1 and n[1] >= 1 and n[2] == 0  # shapes per image; none for the empty mask
        back = {i.name: i.mask() for i in formats.read_cvat_xml(out)}
        assert sorted(back) == ["f0.png", "f1.png"]
        for k in range(2):
            assert np.array_equal(back[f"f{k}.png"], masks[k]), shape


# -------------------------------------------------------------------- COCO
def test_coco_polygon_and_rle(tmp_path):
    from pycocotools import mask as coco_mask

    rle_source = np.zeros((H, W), np.uint8)
    rle_source[5:8, 40:44] = 1
    compressed = coco_mask.encode(np.asfortranarray(rle_source))
    coco = {
        "images": [
            {"id": 1, "file_name": "a.png", "width": W, "height": H},
            {"id": 2, "file_name": "b.png", "width": W, "height": H},
        ],
        "categories": [{"id": 7, "name": "caveline"}],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 7, "segmentation": [[10, 10, 20, 10, 20, 20, 10, 20]]},
            {
                "id": 2,
                "image_id": 1,
                "category_id": 7,
                "segmentation": {"size": [H, W], "counts": compressed["counts"].decode()},
            },
            # Uncompressed RLE is column-major: 2 rows off, 3 on (x=0, y=2..4), the rest off.
            {
                "id": 3,
                "image_id": 2,
                "category_id": 7,
                "iscrowd": 1,
                "segmentation": {"size": [H, W], "counts": [2, 3, W * H - 5]},
            },
        ],
    }
    items = {i.name: i for i in formats.read_labels(_write(tmp_path / "c.json", json.dumps(coco)), "coco")}
    a, b = items["a.png"].mask(), items["b.png"].mask()
    assert a[10:20, 10:20].all() and a.sum() == 100 + 12 and a[5:8, 40:44].all()
    assert b[:, 0].nonzero()[0].tolist() == [2, 3, 4] and b.sum() == 3
    assert items["b.png"].shapes[0]["type"] == "rle" and isinstance(items["b.png"].shapes[0]["counts"], str)


# -------------------------------------------------------------------- LabelMe
def test_labelme_linestrip_and_polygon_from_a_folder(tmp_path):
    folder = tmp_path / "labelme"
    folder.mkdir()
    doc = {
        "version": "5.4.1",
        "imagePath": "..\\frames\\a.jpg",
        "imageWidth": W,
        "imageHeight": H,
        "imageData": None,
        "shapes": [
            {"label": "caveline", "shape_type": "linestrip", "points": [[5.5, 30.5], [30.5, 30.5], [30.5, 45.5]]},
            {"label": "caveline", "shape_type": "polygon", "points": [[40, 2], [50, 2], [50, 12], [40, 12]]},
            {"label": "knot", "shape_type": "point", "points": [[1, 1]]},
        ],
    }
    _write(folder / "a.json", json.dumps(doc))
    [item] = formats.read_labels(folder, "labelme", width_px=3)
    m = item.mask()
    assert m[29:32, 15].tolist() == [1, 1, 1] and m[28, 15] == 0 and m[32, 15] == 0  # first segment, 3 px
    assert m[40, 29:32].tolist() == [1, 1, 1] and m[40, 28] == 0  # bend down
    assert m[2:12, 40:50].all() and m[12, 45] == 0 and m[1, 1] == 0  # polygon; point skipped


# -------------------------------------------------------------------- project + CLI
@pytest.fixture()
def project(tmp_path):
    pool = tmp_path / "pool"
    for name in ("frame_a", "frame_b", "frame_c"):
        write_image(pool / f"{name}.png", np.full((H, W, 3), 90, np.uint8))
    proj = Project.create(tmp_path / "proj", pool)
    yield proj
    proj.close()


def test_import_into_project_and_export_back(project, tmp_path):
    xml = _write(tmp_path / "a.xml", CVAT_XML)
    result = formats.import_hand_labels(project, xml, "cvat", by="tester", labels=["caveline"])
    assert result["imported"] == 2 and sorted(result["frames"]) == ["frame_a", "frame_b"]
    frame = project.frame("frame_a")
    assert frame.status == "hand_labelled" and frame.label_source == "cvat"
    assert frame.label_geometry["shapes"][1]["type"] == "polygon"
    from clvit.io import read_mask

    assert read_mask(project.label_mask_path(frame))[30:40, 30:40].all()
    # Predictions out as CVAT XML, back in: the same pixels.
    pred = np.zeros((H, W), np.uint8)
    pred[10:14, 5:60] = 1
    project.record_prediction(project.frame("frame_c").id, phase=1, model="m", mask=pred, score=0.7)
    out = tmp_path / "out.xml"
    assert formats.export_cvat(project, out)["images"] == 1
    [item] = formats.read_cvat_xml(out)
    assert item.name == "frame_c.png" and np.array_equal(item.mask(), pred)


def test_import_refuses_unknown_frames_and_changes_nothing(project, tmp_path):
    bad = CVAT_XML.replace("frame_b.png", "nowhere.png")
    with pytest.raises(ClvitError, match="nowhere.png"):
        formats.import_hand_labels(project, _write(tmp_path / "bad.xml", bad), "cvat", by="t")
    assert project.status_counts()["hand_labelled"] == 0
    wrong_size = CVAT_XML.replace('width="64" height="48"', 'width="32" height="48"', 1)
    with pytest.raises(ClvitError, match="32x48"):
        formats.import_hand_labels(project, _write(tmp_path / "size.xml", wrong_size), "cvat", by="t")


@pytest.mark.parametrize(
    "text, fmt, message",
    [
        ("<annotations><image name='a' width='x' height='2'/></annotations>", "cvat", "integer width"),
        ("not xml <", "cvat", "not valid XML"),
        ('{"images": []}', "coco", "not COCO JSON"),
        (
            '{"shapes": [{"shape_type": "polygon", "points": [[0, 0]]}], "imagePath": "a.png", '
            '"imageWidth": 8, "imageHeight": 8}',
            "labelme",
            "points",
        ),
    ],
)
def test_bad_files_give_one_error_line_and_exit_2(project, tmp_path, capsys, text, fmt, message):
    bad = _write(tmp_path / "bad.txt", text)
    status = main(["weak", "import", str(project.root), str(bad), "--format", fmt])
    lines = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], lines


def test_cli_import_and_export_cvat_json(project, tmp_path, capsys):
    xml = _write(tmp_path / "a.xml", CVAT_XML)
    assert (
        main(
            [
                "weak",
                "import",
                str(project.root),
                str(xml),
                "--format",
                "cvat",
                "--label",
                "caveline",
                "--width-px",
                "3",
                "--json",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["imported"] == 2 and result["labels"] == {"caveline": 4}
    assert project.frame("frame_b").status == "hand_labelled"
    pred = np.zeros((H, W), np.uint8)
    pred[1:3, 1:3] = 1
    project.record_prediction(project.frame("frame_c").id, phase=1, model="m", mask=pred, score=0.5)
    out = tmp_path / "out.xml"
    assert main(["weak", "export-cvat", str(project.root), str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"images": 1, "shapes": 1, "path": str(out)}
    assert np.array_equal(formats.read_cvat_xml(out)[0].mask(), pred)


def test_cli_runs_as_a_program(project, tmp_path):
    """The installed entry point, once, as a user runs it."""
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "clvit",
            "weak",
            "import",
            str(project.root),
            str(tmp_path / "missing.xml"),
            "--format",
            "cvat",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2 and run.stderr.strip() == f"error: {tmp_path / 'missing.xml'}: no such file or folder"


# -------------------------------------------------------------------- labels never silently wrong
def _label(project, name):
    from clvit.io import read_mask

    frame = project.frame(name)
    return frame, read_mask(project.label_mask_path(frame)) if frame.status == "hand_labelled" else None


def test_coco_box_only_annotations_are_skipped_not_empty_labels(project, tmp_path):
    drawn = np.zeros((H, W), np.uint8)
    drawn[20:22, :] = 1
    project.save_hand_label(project.frame("frame_a").id, drawn, by="alice", source="polyline")
    coco = {
        "images": [
            {"id": 1, "file_name": "frame_a.png", "width": W, "height": H},
            {"id": 2, "file_name": "frame_b.png", "width": W, "height": H},
        ],
        "categories": [{"id": 1, "name": "caveline"}],
        "annotations": [  # CVAT's COCO export writes a box as an empty segmentation
            {"id": 1, "image_id": 1, "category_id": 1, "segmentation": [], "bbox": [0, 0, 10, 10], "area": 100},
            {"id": 2, "image_id": 2, "category_id": 1, "segmentation": [[10, 10, 20, 10, 20, 20, 10, 20]]},
        ],
    }
    result = formats.import_hand_labels(project, _write(tmp_path / "c.json", json.dumps(coco)), "coco", by="t")
    assert result["frames"] == ["frame_b"] and result["imported"] == 1
    assert result["shapes"] == {"imported": {"polygon": 1}, "skipped": {"box": 1}}
    frame, mask = _label(project, "frame_a")
    assert frame.decided_by == "alice" and np.array_equal(mask, drawn)  # the real label stays


def test_cvat_untouched_predictions_are_not_hand_labels_and_a_deleted_one_is_a_correction(project, tmp_path):
    import xml.etree.ElementTree as ET

    pred = np.zeros((H, W), np.uint8)
    pred[10:14, 5:60] = 1
    for name in ("frame_a", "frame_b", "frame_c"):
        project.record_prediction(project.frame(name).id, phase=1, model="m", mask=pred, score=0.5)
    out = tmp_path / "pred.xml"
    formats.export_cvat(project, out)
    # In CVAT: frame_a left alone, frame_b's prediction deleted, frame_c's redrawn (CVAT marks an
    # edited "auto" shape "semi-auto").
    tree = ET.parse(out)
    images = {i.get("name"): i for i in tree.getroot().iter("image")}
    images["frame_b.png"].remove(images["frame_b.png"].find("mask"))
    mask_c = images["frame_c.png"].find("mask")
    images["frame_c.png"].remove(mask_c)
    ET.SubElement(images["frame_c.png"], "polyline", label="caveline", source="semi-auto", points="0,30;64,30")
    tree.write(out)
    result = formats.import_hand_labels(project, out, "cvat", by="t", width_px=2)
    assert result["untouched_predictions"] == ["frame_a"] and result["deleted_predictions"] == ["frame_b"]
    assert sorted(result["frames"]) == ["frame_b", "frame_c"]
    assert project.frame("frame_a").status == "predicted"  # still awaits a decision
    frame, mask = _label(project, "frame_b")
    assert frame.status == "hand_labelled" and mask.sum() == 0  # "no caveline here"
    frame, mask = _label(project, "frame_c")
    assert mask[:, 30].nonzero()[0].tolist() == [29, 30]  # 2 px on the boundary y = 30


def test_cvat_auto_annotation_not_exported_by_us_is_not_a_hand_label(project, tmp_path):
    xml = CVAT_XML.replace('source="manual"', 'source="auto"').replace(
        '<polyline label="caveline" points=', '<polyline label="caveline" source="auto" points='
    )
    xml = xml.replace(
        '<mask label="caveline" rle="1, 2, 3, 2" left="50" top="10" width="4" height="2" source="auto"',
        '<mask label="caveline" rle="1, 2, 3, 2" left="50" top="10" width="4" height="2" source="manual"',
    )
    result = formats.import_hand_labels(project, _write(tmp_path / "a.xml", xml), "cvat", by="t")
    assert result["untouched_predictions"] == ["frame_a"] and result["frames"] == ["frame_b"]  # b has a manual mask
    assert result["deleted_predictions"] == []  # frame_c is empty but we never exported a prediction for it
    assert project.frame("frame_c").status == "unlabelled"


@pytest.mark.parametrize("fmt", ["cvat", "coco"])
def test_duplicate_image_names_are_refused_with_the_names(project, tmp_path, fmt):
    if fmt == "cvat":  # a CVAT project export repeats frame names across tasks
        text = CVAT_XML.replace('name="frame_b.png"', 'name="task2/frame_a.png"')
        path = _write(tmp_path / "dup.xml", text)
    else:
        images = [{"id": k, "file_name": "frame_b.png", "width": W, "height": H} for k in (1, 2)]
        anns = [{"id": k, "image_id": k, "category_id": 1, "segmentation": [[1, 1, 9, 1, 9, 9]]} for k in (1, 2)]
        path = _write(
            tmp_path / "dup.json",
            json.dumps({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "caveline"}]}),
        )
    with pytest.raises(ClvitError, match="more than once.*frame_"):
        formats.import_hand_labels(project, path, fmt, by="t")
    assert project.status_counts()["hand_labelled"] == 0


def test_a_label_that_matches_nothing_is_an_error(project, tmp_path, capsys):
    xml = _write(tmp_path / "a.xml", CVAT_XML)
    assert main(["weak", "import", str(project.root), str(xml), "--format", "cvat", "--label", "cable"]) == 2
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("error:") and "'cable'" in line and "arrow, caveline" in line
    assert project.status_counts()["hand_labelled"] == 0


def test_labelme_skipped_shapes_are_counted_by_kind_and_ignore_regions_are_not_drawn(project, tmp_path, capsys):
    doc = {
        "imagePath": "frame_a.png",
        "imageWidth": W,
        "imageHeight": H,
        "shapes": [
            {"label": "caveline", "shape_type": "linestrip", "points": [[0, 30], [64, 30]]},
            {"label": "caveline", "shape_type": "polygon", "points": [[40, 2], [50, 2], [50, 12], [40, 12]]},
            {"label": "__ignore__", "shape_type": "polygon", "points": [[0, 0], [10, 0], [10, 10], [0, 10]]},
            {"label": "knot", "shape_type": "point", "points": [[1, 1]]},
            {"label": "knot", "shape_type": "circle", "points": [[20, 20], [22, 22]]},
            {"label": "caveline", "shape_type": "mask", "points": [[0, 0], [2, 2]], "mask": "iVBORw0KGgo="},
        ],
    }
    path = _write(tmp_path / "frame_a.json", json.dumps(doc))
    assert main(["weak", "import", str(project.root), str(path), "--format", "labelme", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["shapes"] == {
        "imported": {"linestrip": 1, "polygon": 1},
        "skipped": {"__ignore__": 1, "point": 1, "circle": 1, "mask": 1},
    }
    _, mask = _label(project, "frame_a")
    assert mask[5, 5] == 0 and mask[5, 45] == 1  # the ignore region is not caveline
    assert main(["weak", "import", str(project.root), str(path), "--format", "labelme", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "skipped 4 shapes (1 __ignore__, 1 circle, 1 mask, 1 point)" in text, text


def test_old_labelme_without_image_size_and_json_with_a_bom(project, tmp_path):
    doc = {
        "imagePath": "frame_a.png",
        "shapes": [{"label": "caveline", "shape_type": "linestrip", "points": [[0, 30], [64, 30]]}],
    }
    path = tmp_path / "frame_a.json"
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(doc).encode())  # Windows editors write a BOM
    result = formats.import_hand_labels(project, path, "labelme", by="t", width_px=4)
    assert result["frames"] == ["frame_a"]
    _, mask = _label(project, "frame_a")
    assert mask.shape == (H, W) and mask[:, 30].nonzero()[0].tolist() == [28, 29, 30, 31]
    coco = {
        "images": [{"id": 1, "file_name": "frame_b.png", "width": W, "height": H}],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "segmentation": [[1, 1, 9, 1, 9, 9]]}],
        "categories": [{"id": 1, "name": "caveline"}],
    }
    bom = tmp_path / "c.json"
    bom.write_bytes(b"\xef\xbb\xbf" + json.dumps(coco).encode())
    assert formats.import_hand_labels(project, bom, "coco", by="t")["frames"] == ["frame_b"]
