"""write_cvat_xml and export_cvat: the XML written, read back with ElementTree and checked
against masks drawn here, and what the project remembers of each export."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from clvit.errors import ClvitError
from clvit.io import write_image
from clvit.weak import formats
from clvit.weak.formats.cvat import EXPORT_KEY, _run_lengths, write_cvat_xml
from clvit.weak.project import Project

W, H = 8, 6


def test_brush_mask_xml_by_hand(tmp_path):
    mask = np.zeros((H, W), np.uint8)
    mask[2, 3:5] = 255  # row 2, x 3..4
    mask[3, 4] = 1  # row 3, x 4: box x 3..4, y 2..3 = 2x2, row by row: 1 1 / 0 1
    out = tmp_path / "m.xml"
    assert write_cvat_xml(out, [("a.png", mask), ("b.png", np.zeros((H, W)))], label="rope", task_name="t1") == [1, 0]
    root = ET.parse(out).getroot()
    assert root.tag == "annotations" and root.findtext("version") == "1.1"
    task = root.find("meta/task")
    assert (task.findtext("name"), task.findtext("mode"), task.findtext("size")) == ("t1", "annotation", "2")
    assert (task.findtext("labels/label/name"), task.findtext("labels/label/type")) == ("rope", "mask")
    a, b = root.findall("image")
    assert a.attrib == {"id": "0", "name": "a.png", "width": "8", "height": "6"}
    assert b.attrib == {"id": "1", "name": "b.png", "width": "8", "height": "6"} and len(b) == 0
    (el,) = a
    assert el.tag == "mask" and el.attrib == {
        "rle": "0, 2, 1, 1",
        "left": "3",
        "top": "2",
        "width": "2",
        "height": "2",
        "label": "rope",
        "source": "auto",
        "occluded": "0",
        "z_order": "0",
    }
    assert out.read_bytes().startswith(b"<?xml version='1.0' encoding='utf-8'?>")


def test_polygon_xml_by_hand(tmp_path):
    mask = np.zeros((H, W), np.uint8)
    mask[1:3, 2:5] = 1  # x 2..4, y 1..2: the outline (2, 1) .. (5, 3)
    out = tmp_path / "p.xml"
    assert write_cvat_xml(out, [("a.png", mask)], shape="polygon") == [1]
    root = ET.parse(out).getroot()
    assert root.findtext("meta/task/labels/label/type") == "polygon"
    (el,) = root.find("image")
    assert el.tag == "polygon" and el.get("source") == "auto" and el.get("label") == "caveline"
    corners = sorted(tuple(p.split(",")) for p in el.get("points").split(";"))
    assert corners == [("2.00", "1.00"), ("2.00", "3.00"), ("5.00", "1.00"), ("5.00", "3.00")]
    two = mask.copy()
    two[5, 7] = 1
    assert write_cvat_xml(tmp_path / "two.xml", [("a.png", two)], shape="polygon") == [2]


def test_unknown_shape_is_refused_before_writing(tmp_path):
    with pytest.raises(ClvitError) as e:
        write_cvat_xml(tmp_path / "x.xml", [("a.png", np.ones((2, 2)))], shape="box")
    assert str(e.value) == "shape 'box': expected 'mask' or 'polygon'" and not (tmp_path / "x.xml").exists()


@pytest.mark.parametrize(
    "values,runs",
    [
        ([0, 0, 1, 1, 1, 0], [2, 3, 1]),
        ([1, 1, 0], [0, 2, 1]),  # starts with caveline: an empty run of background first
        ([1], [0, 1]),
        ([0], [1]),
        ([0, 1, 0, 1], [1, 1, 1, 1]),
    ],
)
def test_run_lengths_by_hand(values, runs):
    assert _run_lengths(np.array(values, np.uint8)) == runs


@pytest.fixture()
def project(tmp_path):
    pool = tmp_path / "pool"
    for name in ("a", "b", "c"):
        write_image(pool / f"{name}.png", np.full((H, W, 3), 90, np.uint8))
    proj = Project.create(tmp_path / "proj", pool)
    yield proj
    proj.close()


def test_export_cvat_writes_predicted_frames_and_remembers_the_shapes(project, tmp_path):
    with pytest.raises(ClvitError) as e:
        formats.export_cvat(project, tmp_path / "none.xml")
    assert str(e.value) == f"{project.root}: no predicted frames to export (run 'clvit weak predict' first)"
    pred = np.zeros((H, W), np.uint8)
    pred[1:3, 1:3] = 1
    pred[4, 6] = 1
    project.record_prediction(project.frame("c").id, phase=1, model="m", mask=pred, score=0.5)
    project.record_prediction(project.frame("a").id, phase=1, model="m", mask=np.zeros((H, W), np.uint8), score=0.1)
    project.set_config(**{EXPORT_KEY: {"old": 3}})
    out = tmp_path / "p.xml"
    got = formats.export_cvat(project, out, shape="polygon", label="rope")
    assert got == {"images": 2, "shapes": 2, "path": str(out)}
    assert project.config[EXPORT_KEY] == {"old": 3, "a": 0, "c": 2}  # earlier exports are kept
    names = [i.get("name") for i in ET.parse(out).getroot().iter("image")]
    assert names == ["a.png", "c.png"]  # by frame name
    assert {el.get("label") for el in ET.parse(out).getroot().iter("polygon")} == {"rope"}
    project.decide(project.frame("c").id, "accept", by="t")
    only = formats.export_cvat(project, tmp_path / "s.xml", statuses=["accepted"])
    assert only == {"images": 1, "shapes": 1, "path": str(tmp_path / "s.xml")}  # c alone, one brush mask
    assert [i.get("name") for i in ET.parse(tmp_path / "s.xml").getroot().iter("image")] == ["c.png"]
    assert project.config[EXPORT_KEY] == {"old": 3, "a": 0, "c": 1}


def test_default_label_and_task_name(tmp_path, project):
    out = tmp_path / "d.xml"
    write_cvat_xml(out, [("a.png", np.ones((2, 2)))])
    root = ET.parse(out).getroot()
    assert root.findtext("meta/task/name") == "clvit predictions"
    assert (
        root.findtext("meta/task/labels/label/name") == "caveline"
        and root.find("image/mask").get("label") == "caveline"
    )
    project.record_prediction(project.frame("b").id, phase=1, model="m", mask=np.ones((H, W), np.uint8), score=0.5)
    formats.export_cvat(project, out)
    assert ET.parse(out).getroot().find("image/mask").get("label") == "caveline"
