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
        [{"type": "polyline", "points": [[10.5, 20.5], [50.5, 20.5]], "width_px": 5}], W, H)
    assert mask.dtype == np.uint8 and mask.shape == (H, W)
    assert mask[:, 30].nonzero()[0].tolist() == [18, 19, 20, 21, 22]
    # Round caps: 2 px past the end point along the line, not 3.
    assert mask[20, 52] == 1 and mask[20, 53] == 0 and mask[20, 8] == 1 and mask[20, 7] == 0
    # A diagonal is as wide (measured perpendicular to it) as a horizontal line.
    diag = formats.render_caveline_mask([{"type": "polyline", "points": [[5.5, 5.5], [40.5, 40.5]], "width_px": 5}],
                                        W, H)
    assert diag[20, 20] and diag[20, 23] and not diag[20, 24]  # 3 px across = 2.1 px from the line
    both = formats.render_caveline_mask([{"type": "polyline", "points": [[10.5, 20.5], [50.5, 20.5]], "width_px": 5},
                                         {"type": "polyline", "points": [[5.5, 5.5], [40.5, 40.5]], "width_px": 5}],
                                        W, H)
    assert np.array_equal(both, mask | diag)  # strokes drawn in one go = their union


@pytest.mark.parametrize("width_px, rows, pixels", [
    # A line along the boundary y = 20 between rows 19 and 20: centres lie 0.5, 1.5, ... from it,
    # so W = 2 keeps rows 19, 20 and W = 4 rows 18..21 - exactly W rows. x from 10 to 50: the
    # columns 10..49 have their centre beside the segment; past each end a round cap:
    # W = 2: column 9 (0.5 px off, rows with dy <= sqrt(1 - 0.25) = 0.87: 2 rows), none beyond;
    # W = 4: column 9 (dy <= sqrt(4 - 0.25) = 1.94: 4 rows), column 8 (dy <= sqrt(4 - 2.25) = 1.32: 2 rows).
    (2, [19, 20], 40 * 2 + 2 * 2),
    (4, [18, 19, 20, 21], 40 * 4 + 2 * (4 + 2)),
])
def test_even_width_polyline_covers_exactly_width_rows(width_px, rows, pixels):
    mask = formats.render_caveline_mask([{"type": "polyline", "points": [[10, 20], [50, 20]], "width_px": width_px}],
                                        W, H)
    assert mask[:, 30].nonzero()[0].tolist() == rows
    assert mask.sum() == pixels
    # Off the pixel grid: y = 20.25 with W = 2 keeps the centres 19.5 (0.75 away) and 20.5 (0.25 away).
    off = formats.render_caveline_mask([{"type": "polyline", "points": [[10, 20.25], [50, 20.25]], "width_px": 2}],
                                       W, H)
    assert off[:, 30].nonzero()[0].tolist() == [19, 20]


def test_one_point_polyline_is_a_dot_and_erase_clears():
    dot = {"type": "polyline", "points": [[20.5, 20.5]], "width_px": 7}
    mask = formats.render_caveline_mask([dot], W, H)
    assert mask[20, 17] == 1 and mask[20, 23] == 1 and mask[20, 24] == 0 and mask[17, 17] == 0  # radius 3.5
    base = np.ones((H, W), np.uint8)
    erased = formats.render_caveline_mask([{**dot, "erase": True}], W, H, base=base)
    assert erased[20, 20] == 0 and erased[0, 0] == 1 and erased.sum() == W * H - mask.sum()


def test_polygon_fills_the_pixels_inside():
    mask = formats.render_caveline_mask([{"type": "polygon", "points": [[10, 10], [20, 10], [20, 20], [10, 20]]}],
                                        W, H)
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
    assert a[:, 25].nonzero()[0].tolist() == [18, 19, 20, 21, 22]           # polyline, 5 px
    assert a[30:40, 30:40].all() and a[29, 35] == 0 and a[40, 35] == 0        # polygon filled
    assert a[0, 3] == 0                                                      # "arrow" filtered out
    assert b[20, 4:7].tolist() == [1, 1, 1] and b[20, 3] == 0 and b[20, 7] == 0  # width from the attribute
    # CVAT mask: 4x2 box at (50, 10), runs 1 off, 2 on, 3 off, 2 on (row-major).
    assert b[10, 50:54].tolist() == [0, 1, 1, 0] and b[11, 50:54].tolist() == [0, 0, 1, 1]
    assert items[0].geometry("cvat")["shapes"][0]["width_px"] == 5.0
    everything = formats.read_labels(tmp_path / "a.xml", "cvat")
    assert everything[0].mask()[0, 3] == 1 and "arrow" in everything[0].labels


def test_cvat_export_round_trips_through_the_importer(tmp_path):
    # Thin diagonal lines (staircase edges, 8-connected corners), a dot, and an empty mask.
    masks = [formats.render_caveline_mask([{"type": "polyline", "points": [[1.3, 4.2], [30.7, 40.1], [62.2, 9.9]],
                                            "width_px": 2}], W, H),
             formats.render_caveline_mask([{"type": "polyline", "points": [[3, 45], [60, 2]], "width_px": 5},
                                           {"type": "polyline", "points": [[50.5, 40.5]], "width_px": 4}], W, H),
             np.zeros((H, W), np.uint8)]
    for shape in ("mask", "polygon"):
        out = tmp_path / f"pred_{shape}.xml"
        n = formats.write_cvat_xml(out, [(f"f{k}.png", m) for k, m in enumerate(masks)], shape=shape)
        assert n >= 2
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
        "images": [{"id": 1, "file_name": "a.png", "width": W, "height": H},
                   {"id": 2, "file_name": "b.png", "width": W, "height": H}],
        "categories": [{"id": 7, "name": "caveline"}],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 7, "segmentation": [[10, 10, 20, 10, 20, 20, 10, 20]]},
            {"id": 2, "image_id": 1, "category_id": 7,
             "segmentation": {"size": [H, W], "counts": compressed["counts"].decode()}},
            # Uncompressed RLE is column-major: 2 rows off, 3 on (x=0, y=2..4), the rest off.
            {"id": 3, "image_id": 2, "category_id": 7, "iscrowd": 1,
             "segmentation": {"size": [H, W], "counts": [2, 3, W * H - 5]}},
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
    doc = {"version": "5.4.1", "imagePath": "..\\frames\\a.jpg", "imageWidth": W, "imageHeight": H, "imageData": None,
           "shapes": [
               {"label": "caveline", "shape_type": "linestrip", "points": [[5.5, 30.5], [30.5, 30.5], [30.5, 45.5]]},
               {"label": "caveline", "shape_type": "polygon", "points": [[40, 2], [50, 2], [50, 12], [40, 12]]},
               {"label": "knot", "shape_type": "point", "points": [[1, 1]]},
           ]}
    _write(folder / "a.json", json.dumps(doc))
    [item] = formats.read_labels(folder, "labelme", width_px=3)
    m = item.mask()
    assert m[29:32, 15].tolist() == [1, 1, 1] and m[28, 15] == 0 and m[32, 15] == 0  # first segment, 3 px
    assert m[40, 29:32].tolist() == [1, 1, 1] and m[40, 28] == 0                      # bend down
    assert m[2:12, 40:50].all() and m[12, 45] == 0 and m[1, 1] == 0                   # polygon; point skipped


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


@pytest.mark.parametrize("text, fmt, message", [
    ("<annotations><image name='a' width='x' height='2'/></annotations>", "cvat", "integer width"),
    ("not xml <", "cvat", "not valid XML"),
    ('{"images": []}', "coco", "not COCO JSON"),
    ('{"shapes": [{"shape_type": "polygon", "points": [[0, 0]]}], "imagePath": "a.png", '
     '"imageWidth": 8, "imageHeight": 8}', "labelme", "points"),
])
def test_bad_files_give_one_error_line_and_exit_2(project, tmp_path, capsys, text, fmt, message):
    bad = _write(tmp_path / "bad.txt", text)
    status = main(["weak", "import", str(project.root), str(bad), "--format", fmt])
    lines = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], lines


def test_cli_import_and_export_cvat_json(project, tmp_path, capsys):
    xml = _write(tmp_path / "a.xml", CVAT_XML)
    assert main(["weak", "import", str(project.root), str(xml), "--format", "cvat", "--label", "caveline",
                 "--width-px", "3", "--json"]) == 0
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
    run = subprocess.run([sys.executable, "-m", "clvit", "weak", "import", str(project.root),
                          str(tmp_path / "missing.xml"), "--format", "cvat"], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 2 and run.stderr.strip() == f"error: {tmp_path / 'missing.xml'}: no such file or folder"
