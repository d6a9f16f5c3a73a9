"""import_hand_labels and read_labels on small projects: name matching, what is refused with
which message, dry runs, counts, and the line `clvit weak import` prints."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clvit.errors import ClvitError
from clvit.io import write_image
from clvit.weak import formats
from clvit.weak.formats.importer import format_import, read_labels
from clvit.weak.project import Project

W, H = 16, 12
POLY = [[2, 2], [6, 2], [6, 6], [2, 6]]  # the 4x4 pixels x, y in 2..5


@pytest.fixture()
def project(tmp_path):
    pool = tmp_path / "pool"
    for name in ("a", "b", "c", "d", "e", "f", "g"):
        write_image(pool / f"{name}.png", np.full((H, W, 3), 90, np.uint8))
    write_image(pool / "h.jpg", np.full((H, W, 3), 90, np.uint8))  # matched by its stem
    proj = Project.create(tmp_path / "proj", pool)
    yield proj
    proj.close()


def labelme_folder(tmp_path, names, shape_type="polygon", points=POLY, **extra):
    folder = tmp_path / "lm"
    folder.mkdir(parents=True, exist_ok=True)
    for k, name in enumerate(names):
        doc = {
            "imagePath": name,
            "imageWidth": W,
            "imageHeight": H,
            **extra,
            "shapes": [{"label": "caveline", "shape_type": shape_type, "points": points}],
        }
        (folder / f"{k:02d}.json").write_text(json.dumps(doc))
    return folder


def message(call, *args, **kw) -> str:
    with pytest.raises(ClvitError) as e:
        call(*args, **kw)
    return str(e.value)


def test_names_match_by_file_name_then_by_stem_ignoring_folders(project, tmp_path):
    folder = labelme_folder(tmp_path, ["C:\\work\\frames\\a.png", "clip/b.png", "h.png"])
    result = formats.import_hand_labels(project, folder, "labelme", by="bo")
    assert sorted(result["frames"]) == ["a", "b", "h"] and result["imported"] == 3
    assert result["labels"] == {"caveline": 3} and result["shapes"] == {"imported": {"polygon": 3}, "skipped": {}}
    assert result["unmatched"] == [] and result["untouched_predictions"] == [] and result["deleted_predictions"] == []
    frame = project.frame("h")
    assert frame.status == "hand_labelled" and frame.label_source == "labelme" and frame.decided_by == "bo"
    assert frame.label_geometry["source"] == "labelme" and frame.label_geometry["shapes"][0]["type"] == "polygon"
    from clvit.io import read_mask

    want = np.zeros((H, W), np.uint8)
    want[2:6, 2:6] = 1
    assert np.array_equal(read_mask(project.label_mask_path(frame)) > 0, want > 0)


def test_dry_run_checks_and_counts_but_saves_nothing(project, tmp_path):
    folder = labelme_folder(tmp_path, ["a.png", "b.png"])
    result = formats.import_hand_labels(project, folder, "labelme", by="t", dry_run=True)
    assert result["imported"] == 0 and result["frames"] == ["a", "b"]
    assert project.status_counts()["hand_labelled"] == 0


def test_many_unmatched_names_are_listed_five_at_a_time(project, tmp_path):
    folder = labelme_folder(tmp_path, [f"x{k}.png" for k in range(6)] + ["a.png"])
    got = message(formats.import_hand_labels, project, folder, "labelme", by="t")
    assert got == f"{folder}: 6 image(s) match no frame of the project: x0.png, x1.png, x2.png, x3.png, x4.png ..."
    folder = labelme_folder(tmp_path / "few", ["y.png"])
    assert message(formats.import_hand_labels, project, folder, "labelme", by="t") == (
        f"{folder}: 1 image(s) match no frame of the project: y.png"
    )


def test_repeated_frames_are_listed_with_the_names_that_repeat_them(project, tmp_path):
    folder = labelme_folder(tmp_path, ["a.png", "t2/a.png", "b.png"])
    assert message(formats.import_hand_labels, project, folder, "labelme", by="t") == (
        f"{folder}: 1 frame(s) named more than once in the file: a as a.png, t2/a.png; import one task or subset at a time"
    )
    many = labelme_folder(tmp_path / "many", [f"{p}/{n}.png" for n in "abcdef" for p in ("x", "y")])
    got = message(formats.import_hand_labels, project, many, "labelme", by="t")
    assert got.startswith(f"{many}: 6 frame(s) named more than once in the file: a as x/a.png, y/a.png; b as ")
    assert got.endswith("e as x/e.png, y/e.png ...; import one task or subset at a time")


def test_old_labelme_files_take_the_frame_size(project, tmp_path):
    folder = tmp_path / "old"
    folder.mkdir()
    (folder / "a.json").write_text(
        json.dumps({"imagePath": "a.png", "shapes": [{"shape_type": "polygon", "points": POLY}]})
    )
    result = formats.import_hand_labels(project, folder, "labelme", by="t")
    assert result["frames"] == ["a"]
    assert project.frame("a").label_geometry["width"] == W and project.frame("a").label_geometry["height"] == H
    far = tmp_path / "far"
    far.mkdir()
    (far / "a.json").write_text(
        json.dumps({"imagePath": "a.png", "shapes": [{"shape_type": "polygon", "points": [[0, 0], [100, 0], [0, 5]]}]})
    )
    assert message(formats.import_hand_labels, project, far, "labelme", by="t").startswith(
        f"{far}: a.png[0]: bad point [100, 0]"
    )


def test_read_labels_refuses_bad_arguments(tmp_path):
    folder = labelme_folder(tmp_path, ["a.png"])
    assert message(read_labels, folder, "voc") == "format 'voc': expected one of cvat, coco, labelme"
    assert message(read_labels, folder, "labelme", width_px=0.4) == "--width-px 0.4: expected a number in [0.5, 200]"
    assert message(read_labels, folder, "labelme", width_px=201) == "--width-px 201: expected a number in [0.5, 200]"
    assert read_labels(folder, "labelme", width_px=0.5) and read_labels(folder, "labelme", width_px=200)
    assert message(read_labels, tmp_path / "nope.xml", "cvat") == f"{tmp_path / 'nope.xml'}: no such file or folder"
    assert message(read_labels, folder, "labelme", labels=["arrow", "rope"]) == (
        f"{folder}: --label 'arrow' matches no caveline shape (labels in the file: caveline)"
    )
    skipped = labelme_folder(tmp_path / "pts", ["a.png"], shape_type="point", points=[[1, 1]])
    assert message(read_labels, skipped, "labelme", labels=["caveline"]) == (
        f"{skipped}: --label 'caveline' matches no caveline shape (labels in the file: caveline)"
    )
    empty = tmp_path / "c.json"
    empty.write_text(json.dumps({"images": [], "annotations": []}))
    assert (
        message(read_labels, empty, "coco", labels=["x"])
        == f"{empty}: --label 'x' matches no caveline shape (labels in the file: none)"
    )


def test_read_labels_passes_width_labels_and_report_to_the_reader(tmp_path):
    folder = labelme_folder(tmp_path, ["a.png"], shape_type="linestrip", points=[[0, 6], [16, 6]])
    report = formats.ImportReport()
    [item] = read_labels(folder, "labelme", width_px=4, labels=["caveline"], report=report)
    assert item.shapes[0]["width_px"] == 4.0 and report.labels_seen == {"caveline": 1}
    assert item.mask()[:, 8].nonzero()[0].tolist() == [4, 5, 6, 7]
    assert read_labels(folder, "labelme", labels=[])[0].labels == ["caveline"]  # empty: every label


def test_format_import_line():
    result = {
        "frames": ["a", "b"],
        "labels": {"caveline": 3, "": 1},
        "shapes": {"imported": {}, "skipped": {"point": 2, "box": 1}},
        "untouched_predictions": ["c"],
        "deleted_predictions": ["d", "e"],
    }
    assert format_import(result, "f.xml") == (
        "imported 2 hand labels from f.xml (1 (no label), 3 caveline); skipped 3 shapes (1 box, 2 point); "
        "1 untouched predictions left as they are; 2 deleted predictions saved as 'no caveline'"
    )
    quiet = dict(
        result,
        labels={"caveline": 2},
        shapes={"imported": {}, "skipped": {}},
        untouched_predictions=[],
        deleted_predictions=[],
    )
    assert format_import(quiet, "f.xml", dry_run=True) == "would import 2 hand labels from f.xml (2 caveline)"


def test_untouched_needs_every_exported_shape_still_there(project, tmp_path):
    """An image whose machine-made shapes are fewer than we exported lost one to the annotator:
    a correction, imported; as many as exported: untouched."""
    pred = np.zeros((H, W), np.uint8)
    pred[1:3, 1:4] = 1
    pred[8:10, 10:14] = 1  # two regions: two polygons
    project.record_prediction(project.frame("a").id, phase=1, model="m", mask=pred, score=0.5)
    project.record_prediction(project.frame("b").id, phase=1, model="m", mask=pred, score=0.5)
    out = tmp_path / "p.xml"
    assert formats.export_cvat(project, out, shape="polygon")["shapes"] == 4
    import xml.etree.ElementTree as ET

    tree = ET.parse(out)
    b = [i for i in tree.getroot().iter("image") if i.get("name") == "b.png"][0]
    b.remove(b.find("polygon"))  # one of b's two left
    tree.write(out)
    result = formats.import_hand_labels(project, out, "cvat", by="t")
    assert result["untouched_predictions"] == ["a"] and result["frames"] == ["b"]
    assert result["deleted_predictions"] == [] and result["imported"] == 1


def test_exactly_five_unmatched_or_repeated_names_are_listed_without_dots(project, tmp_path):
    folder = labelme_folder(tmp_path / "u", [f"x{k}.png" for k in range(5)])
    assert message(formats.import_hand_labels, project, folder, "labelme", by="t").endswith("x3.png, x4.png")
    folder = labelme_folder(tmp_path / "r", [f"{p}/{n}.png" for n in "abcde" for p in ("x", "y")])
    assert message(formats.import_hand_labels, project, folder, "labelme", by="t").endswith(
        "e as x/e.png, y/e.png; import one task or subset at a time"
    )


@pytest.mark.parametrize("n,shown", [(19, False), (20, True)])
def test_a_progress_bar_from_twenty_labels_on(tmp_path, capsys, n, shown):
    pool = tmp_path / "pool"
    for k in range(n):
        write_image(pool / f"f{k:02d}.png", np.full((H, W, 3), 90, np.uint8))
    with Project.create(tmp_path / "proj", pool) as proj:
        folder = labelme_folder(tmp_path, [f"f{k:02d}.png" for k in range(n)])
        capsys.readouterr()
        assert formats.import_hand_labels(proj, folder, "labelme", by="t")["imported"] == n
    err = capsys.readouterr().err
    if shown:
        assert "import labelme: 100%" in err and f"{n}/{n}" in err and "label/s" in err
    else:
        assert err == ""
