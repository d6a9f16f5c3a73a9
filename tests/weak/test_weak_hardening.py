"""Hostile annotation files and review API requests: each ends in a result or one ClvitError
(the API: a 4xx JSON error), within a time and memory bound (tests/_fuzz.py).

Three parts: the corpus (the small files and bodies that once crashed these readers, made here,
so no outside data is needed), tests of the defects one by one, and the property-based fuzz
tests (marker `fuzz`; `make fuzz` runs the long profile).
"""

from __future__ import annotations

import json
import struct
import tracemalloc
import xml.etree.ElementTree as ET
import zlib
from urllib.parse import urlencode

import numpy as np
import pytest
from _fuzz import FUZZ, memory_bound, result_or_clvit_error
from hypothesis import example, given
from hypothesis import strategies as st

from clvit.errors import ClvitError
from clvit.io import MAX_IMAGE_PIXELS, read_mask, write_image
from clvit.weak import formats
from clvit.weak.formats.shapes import decode_rle, mask_to_rle_shape, rle_runs
from clvit.weak.project import Project
from clvit.weak.review import CSRF_HEADER, create_app

W, H = 32, 24  # the frames of the test project
POST = {CSRF_HEADER: "1"}


# ==================================================================== the corpus
def forged_png(width: int, height: int) -> bytes:
    """A PNG of a few bytes whose header claims width x height RGB pixels."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    body = chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")
    return b"\x89PNG\r\n\x1a\n" + body


def _cvat(image_attributes: str, shapes: str) -> bytes:
    return f"<annotations><image {image_attributes}>{shapes}</image></annotations>".encode()


def _coco(width, height, segmentation) -> bytes:
    return json.dumps(
        {
            "images": [{"id": 1, "file_name": "frame_000.png", "width": width, "height": height}],
            "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "segmentation": segmentation}],
            "categories": [{"id": 1, "name": "caveline"}],
        }
    ).encode()


def _labelme(width, height) -> bytes:
    shape = {"label": "caveline", "shape_type": "linestrip", "points": [[1, 1], [9, 9]]}
    return json.dumps(
        {"imagePath": "frame_000.png", "imageWidth": width, "imageHeight": height, "shapes": [shape]}
    ).encode()


HUGE = 100_000  # a side: 10^10 pixels claimed
# name -> (format, file bytes, what the one error line says)
CORPUS = {
    "cvat_no_name": (
        "cvat",
        _cvat('width="32" height="24"', '<polyline label="c" points="1,1;9,9"/>'),
        "no name attribute",
    ),
    "cvat_huge_mask": (
        "cvat",
        _cvat(
            f'name="frame_000.png" width="{HUGE}" height="{HUGE}"',
            f'<mask label="c" rle="0, {HUGE * HUGE}" left="0" top="0" width="{HUGE}" height="{HUGE}"/>',
        ),
        "pixels",
    ),
    "coco_huge_rle": ("coco", _coco(HUGE, HUGE, {"size": [HUGE, HUGE], "counts": [0, HUGE * HUGE]}), "pixels"),
    "coco_huge_polygon": ("coco", _coco(HUGE, HUGE, [[0, 0, 10, 0, 10, 10]]), "pixels"),
    "coco_infinite_width": (
        "coco",
        b'{"images": [{"id": 1, "file_name": "a.png", "width": 1e999, "height": 4}], "annotations": []}',
        "width and height",
    ),
    "coco_negative_rle": ("coco", _coco(W, H, {"size": [H, W], "counts": [-1, W * H + 1]}), "negative"),
    "coco_non_ascii_rle": ("coco", _coco(W, H, {"size": [H, W], "counts": "0é"}), "ASCII"),
    "coco_garbage_rle": ("coco", _coco(W, H, {"size": [H, W], "counts": "zzzz~~"}), "outside"),
    "coco_rle_overrun": ("coco", _coco(W, H, {"size": [H, W], "counts": "0" + "o" * 12 + "1"}), "groups"),
    "coco_rle_wrong_total": ("coco", _coco(W, H, {"size": [H, W], "counts": "52"}), "add up to 7"),
    "coco_unhashable_ids": (
        "coco",
        b'{"images": [{"id": [1], "file_name": "a.png", "width": 4, "height": 4}], "annotations": []}',
        "image id",
    ),
    "coco_deep_nesting": (
        "coco",
        b'{"images": [], "annotations": ' + b"[" * 100_000 + b"]" * 100_000 + b"}",
        "nested too deeply",
    ),
    "labelme_deep_nesting": (
        "labelme",
        b'{"imagePath": "a.png", "shapes": [' + b'{"a": ' * 50_000 + b"1" + b"}" * 50_000 + b"]}",
        "nested too deeply",
    ),
    "labelme_huge": ("labelme", _labelme(HUGE, HUGE), "pixels"),
    "labelme_infinite": (
        "labelme",
        b'{"imagePath": "a.png", "imageWidth": -1e999, "imageHeight": 4, "shapes": []}',
        "imageWidth",
    ),
}


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_corpus_file_ends_in_one_error_naming_the_file(tmp_path, name):
    fmt, data, says = CORPUS[name]
    path = tmp_path / f"{name}.{'xml' if fmt == 'cvat' else 'json'}"
    path.write_bytes(data)
    with memory_bound(), pytest.raises(ClvitError) as caught:
        for item in formats.read_labels(path, fmt):
            item.mask()
    message = str(caught.value)
    assert str(path) in message and says in message and "\n" not in message


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_corpus_file_through_the_cli_is_one_error_line_and_exit_2(project_path, tmp_path, capsys, name):
    from clvit.cli import main

    fmt, data, says = CORPUS[name]
    path = tmp_path / f"{name}.{'xml' if fmt == 'cvat' else 'json'}"
    path.write_bytes(data)
    status = main(["weak", "import", str(project_path), str(path), "--format", fmt])
    lines = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("error:") and says in lines[0], lines


# ==================================================================== readers, one defect at a time
def test_rle_runs_agree_with_pycocotools_on_random_masks():
    rng = np.random.default_rng(1)
    for _ in range(30):
        h, w = rng.integers(1, 40, 2)
        mask = (rng.random((h, w)) < rng.random()).astype(np.uint8)
        shape = mask_to_rle_shape(mask)  # pycocotools' encoder: the reference
        assert np.array_equal(decode_rle(shape, int(w), int(h)), mask)
        runs = rle_runs(shape["counts"], int(w), int(h))
        assert runs.sum() == w * h and np.array_equal(
            np.repeat(np.arange(len(runs)) % 2, runs), mask.T.ravel()
        )  # down the columns


def test_rle_counts_are_checked_by_hand_worked_strings():
    # "0" is 0, "1" is 1, ":" (58) is 10: runs 0, 1, then 10 (the third number: no difference).
    assert rle_runs("01:", 11, 1).tolist() == [0, 1, 10]
    # From the fourth number on, differences to the number two before: "0" "1" "2" "1" -> 0, 1, 2, 1 + 1.
    assert rle_runs("0121", 5, 1).tolist() == [0, 1, 2, 2]
    # "_" (95) is 47 = 0x2f: the low 5 bits 15 and a continuation, then "0" (0): 15. "O" (79) is 31,
    # the sign bit 0x10 set in a last group: 31 - 32 = -1; as the fourth number the run is 3 + (-1).
    assert rle_runs("_035O", 25, 1).tolist() == [15, 3, 5, 2]
    with pytest.raises(ClvitError, match="negative"):
        rle_runs("04O", 4, 1)  # the third number: -1 stands as it is
    with pytest.raises(ClvitError, match="middle of a number"):
        rle_runs("0_", 4, 1)
    with pytest.raises(ClvitError, match="longer than the image"):
        rle_runs([2**70, 2**64 - 2**70 + 4], 4, 1)  # adds up to 4 in 64-bit arithmetic


def test_review_api_refuses_bad_rle_labels_deep_json_and_huge_ids(client):
    fid = 1
    for counts, says in ([-1, W * H + 1], "negative"), ("0é", "ASCII"), ("zzzz~~", "outside"), ("52", "add up"):
        body = {"shapes": [{"type": "rle", "size": [H, W], "counts": counts}], "base": "empty"}
        r = client.post(f"/api/frames/{fid}/label", json=body, headers=POST)
        assert r.status_code == 400 and says in r.json["error"], (counts, r.status_code, r.data[:200])
    deep = "[" * 100_000 + "]" * 100_000
    for url in (f"/api/frames/{fid}/decision", f"/api/frames/{fid}/label", "/api/undo"):
        r = client.post(url, data=deep, content_type="application/json", headers=POST)
        assert r.status_code == 400 and "error" in r.json
    for big in (2**63, 2**64 + 5, 10**30):
        r = client.post(f"/api/frames/{big}/decision", json={"action": "accept"}, headers=POST)
        assert r.status_code == 400 and "out of range" in r.json["error"]
        assert client.get(f"/api/frames/{big}").status_code == 400
        assert client.get(f"/frames/{big}/image").status_code == 400
        r = client.post("/api/undo", json={"frame_id": big}, headers=POST)
        assert r.status_code == 400 and "out of range" in r.json["error"]
    with Project.open(client.application.extensions["clvit_project"].root) as project:
        assert project.decisions() == []  # nothing above changed the project


def test_review_app_refuses_a_decompression_bomb_before_decoding_it(client, project_path):
    with Project.open(project_path) as project:
        frame = project.frame(2)
        project.image_path(frame).write_bytes(forged_png(HUGE, HUGE))
        project.prediction_mask_path(project.frame(3)).write_bytes(forged_png(HUGE, HUGE))
        project.prediction_mask_path(project.frame(4)).write_bytes(forged_png(W + 1, H))
    for url in (
        "/frames/2/image",
        "/frames/2/image?w=64",
        "/frames/3/overlay/prediction.png",
        "/frames/3/overlay/prediction.png?w=16",
    ):
        r = client.get(url)
        assert r.status_code == 400 and "pixels" in r.json["error"], (url, r.status_code, r.data[:200])
    r = client.post("/api/frames/2/label", json={"shapes": [], "base": "empty"}, headers=POST)
    assert r.status_code == 400 and "pixels" in r.json["error"]
    r = client.post("/api/frames/3/label", json={"shapes": [], "base": "prediction"}, headers=POST)
    assert r.status_code == 400 and "pixels" in r.json["error"]
    r = client.post("/api/frames/4/label", json={"shapes": [], "base": "prediction"}, headers=POST)
    assert r.status_code == 400 and "not the frame's size" in r.json["error"]


def test_claimed_size_is_checked_against_the_frame_before_anything_is_drawn(project_path, tmp_path):
    # Within the pixel limit, but not the frame's size: refused before a 10^8-pixel mask exists.
    side = int(MAX_IMAGE_PIXELS**0.5)
    path = tmp_path / "big.xml"
    path.write_bytes(
        _cvat(
            f'name="frame_000.png" width="{side}" height="{side}"',
            f'<mask label="caveline" rle="0, {side * side}" left="0" top="0" width="{side}" height="{side}"/>',
        )
    )
    with Project.open(project_path) as project:
        tracemalloc.start()
        try:
            with pytest.raises(ClvitError, match=f"{side}x{side} in the file but the frame it matches is {W}x{H}"):
                formats.import_hand_labels(project, path, "cvat", by="alice")
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 10 * 1024 * 1024, f"{peak / 2**20:.0f} MiB allocated before refusing"
        assert project.decisions() == []


def test_coco_rle_of_the_frame_size_imports_unchanged(project_path, tmp_path):
    # The other side of the check: an RLE of the frame's size is checked without being drawn at
    # read time, then drawn once at import, pixel for pixel.
    mask = np.zeros((H, W), np.uint8)
    mask[5:9, 3:20] = 1
    path = tmp_path / "ok.json"
    path.write_bytes(_coco(W, H, {"size": [H, W], "counts": mask_to_rle_shape(mask)["counts"]}))
    with Project.open(project_path) as project:
        result = formats.import_hand_labels(project, path, "coco", by="alice")
        assert result["frames"] == ["frame_000"]
        assert np.array_equal(read_mask(project.label_mask_path(project.frame("frame_000"))), mask)


# ==================================================================== fixtures
def _make_project(root) -> Project:
    pool = root / "pool"
    rng = np.random.default_rng(0)
    for k in range(6):
        write_image(pool / f"frame_{k:03d}.png", rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    project = Project.create(root / "proj", pool, site="testcave")
    for k, frame in enumerate(project.frames(order="name")):
        mask = np.zeros((H, W), np.uint8)
        mask[:, 2 + 4 * k] = 1
        project.record_prediction(frame.id, 1, "m.safetensors", mask, 0.1 + 0.15 * k)
    return project


@pytest.fixture()
def project_path(tmp_path):
    _make_project(tmp_path).close()
    return tmp_path / "proj"


@pytest.fixture()
def client(project_path):
    app = create_app(project_path, by="alice")
    yield app.test_client()
    app.extensions["clvit_project"].close()


@pytest.fixture(scope="module")
def fuzz_client(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz_review")
    _make_project(root).close()
    app = create_app(root / "proj", by="fuzz")
    yield app.test_client()
    app.extensions["clvit_project"].close()


# ==================================================================== fuzz: annotation files
SIZES = st.one_of(st.integers(-2, 40), st.sampled_from([0, HUGE, 2**31, 2**63, 10**30]))
NUMBER_TEXT = st.one_of(SIZES.map(str), st.sampled_from(["", "1.5", "nan", "inf", "-0", "1e3", " 7 ", "x"]))
SAFE_TEXT = st.text(st.characters(blacklist_categories=("Cs",)), max_size=8)
JSON_LEAVES = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=True), SAFE_TEXT)
JSON_VALUES = st.recursive(
    JSON_LEAVES,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(SAFE_TEXT, inner, max_size=4),
    max_leaves=12,
)
COORDS = st.one_of(st.floats(-50, 80), st.sampled_from([float("nan"), float("inf"), -1e308]))
RLE_TEXT = st.text(st.characters(min_codepoint=40, max_codepoint=130), max_size=24)


@st.composite
def points_text(draw):
    pairs = draw(st.lists(st.tuples(COORDS, COORDS), max_size=6))
    text = ";".join(f"{x:g},{y:g}" for x, y in pairs)
    return draw(st.sampled_from([text, text + ";", text.replace(",", ";"), "1,2,3", ""]))


@st.composite
def cvat_files(draw) -> bytes:
    root = ET.Element(draw(st.sampled_from(["annotations", "annotations", "annotations", "track"])))
    for _ in range(draw(st.integers(0, 3))):
        image = ET.SubElement(root, "image")
        if draw(st.integers(0, 4)):
            image.set("name", draw(st.sampled_from(["frame_000.png", "a/b.jpg", ""]) | SAFE_TEXT))
        for key in ("width", "height"):
            if draw(st.integers(0, 5)):
                image.set(key, draw(NUMBER_TEXT))
        for _ in range(draw(st.integers(0, 3))):
            tag = draw(st.sampled_from(["polyline", "polygon", "mask", "points", "box"]))
            shape = ET.SubElement(image, tag, label=draw(st.sampled_from(["caveline", "other", ""])))
            if draw(st.booleans()):
                shape.set("source", draw(st.sampled_from(["auto", "manual", "semi-auto"])))
            if tag == "mask":
                box = [draw(st.integers(-1, 12)) for _ in range(4)]
                for key, value in zip(("left", "top", "width", "height"), box, strict=True):
                    shape.set(key, str(value))
                runs = draw(st.lists(st.integers(-2, 60), max_size=8))
                if draw(st.booleans()) and box[2] > 0 and box[3] > 0:
                    runs = runs + [max(0, box[2] * box[3] - sum(runs))]
                shape.set("rle", draw(st.sampled_from([", ".join(map(str, runs)), "1,,2", "a, b"])))
            else:
                shape.set("points", draw(points_text()))
                if draw(st.booleans()):
                    ET.SubElement(shape, "attribute", name="width_px").text = draw(NUMBER_TEXT)
    data = ET.tostring(root)
    if draw(st.integers(0, 5)) == 0:  # a damaged file
        cut = draw(st.integers(0, len(data)))
        data = data[:cut] + draw(st.binary(max_size=8)) + data[cut + 1 :]
    return data


def _maybe(draw, value):
    """Usually `value`, sometimes any JSON value in its place."""
    return draw(JSON_VALUES) if draw(st.integers(0, 7)) == 0 else value


@st.composite
def coco_files(draw) -> bytes:
    images = [
        {
            "id": _maybe(draw, k),
            "file_name": _maybe(draw, f"frame_{k:03d}.png"),
            "width": _maybe(draw, draw(SIZES)),
            "height": _maybe(draw, draw(SIZES)),
        }
        for k in range(draw(st.integers(0, 2)))
    ]
    annotations = []
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["polygon", "rle_text", "rle_list", "box"]))
        if kind == "polygon":
            segmentation = [draw(st.lists(COORDS, max_size=10))]
        elif kind == "box":
            segmentation = []
        else:
            size = draw(st.sampled_from([[H, W], [0, 0], [HUGE, HUGE]]) | st.lists(SIZES, max_size=3))
            counts = draw(RLE_TEXT) if kind == "rle_text" else draw(st.lists(st.integers(-3, W * H + 3), max_size=8))
            segmentation = {"size": size, "counts": counts}
        annotations.append(
            {
                "id": len(annotations),
                "image_id": _maybe(draw, draw(st.integers(0, 2))),
                "category_id": _maybe(draw, 1),
                "segmentation": _maybe(draw, segmentation),
            }
        )
    data = {
        "images": _maybe(draw, images),
        "annotations": _maybe(draw, annotations),
        "categories": _maybe(draw, [{"id": 1, "name": "caveline"}]),
    }
    return json.dumps(_maybe(draw, data)).encode()


@st.composite
def labelme_files(draw) -> bytes:
    shapes = [
        {
            "label": _maybe(draw, draw(st.sampled_from(["caveline", "__ignore__", "x"]))),
            "shape_type": _maybe(
                draw, draw(st.sampled_from(["linestrip", "line", "polygon", "rectangle", "circle", "mask", None]))
            ),
            "points": _maybe(draw, draw(st.lists(st.lists(COORDS, max_size=3), max_size=5))),
        }
        for _ in range(draw(st.integers(0, 3)))
    ]
    data = {"imagePath": _maybe(draw, "frame_000.png"), "shapes": _maybe(draw, shapes)}
    for key in ("imageWidth", "imageHeight"):
        if draw(st.integers(0, 4)):
            data[key] = _maybe(draw, draw(SIZES))
    text = json.dumps(_maybe(draw, data))
    return (b"\xef\xbb\xbf" if draw(st.integers(0, 6)) == 0 else b"") + text.encode()


def _read_and_draw(path, fmt):
    items = formats.read_labels(path, fmt)
    for item in items:
        if item.width is not None:
            assert item.mask().shape == (item.height, item.width)
    return items


@pytest.mark.fuzz
@FUZZ
@given(data=cvat_files())
@example(data=CORPUS["cvat_no_name"][1])
@example(data=CORPUS["cvat_huge_mask"][1])
def test_fuzz_cvat_files(tmp_path, data):
    path = tmp_path / "f.xml"
    path.write_bytes(data)
    result_or_clvit_error(_read_and_draw, path, "cvat")


@pytest.mark.fuzz
@FUZZ
@given(data=coco_files())
@example(data=CORPUS["coco_huge_rle"][1])
@example(data=CORPUS["coco_negative_rle"][1])
@example(data=CORPUS["coco_non_ascii_rle"][1])
def test_fuzz_coco_files(tmp_path, data):
    path = tmp_path / "f.json"
    path.write_bytes(data)
    result_or_clvit_error(_read_and_draw, path, "coco")


@pytest.mark.fuzz
@FUZZ
@given(data=labelme_files())
@example(data=CORPUS["labelme_huge"][1])
def test_fuzz_labelme_files(tmp_path, data):
    path = tmp_path / "f.json"
    path.write_bytes(data)
    result_or_clvit_error(_read_and_draw, path, "labelme")


# ==================================================================== fuzz: the review API
@st.composite
def label_bodies(draw):
    shapes = []
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["polyline", "polygon", "rle", "circle"]))
        if kind == "rle":
            shape = {
                "type": "rle",
                "size": _maybe(draw, [H, W]),
                "counts": draw(RLE_TEXT | st.lists(st.integers(-3, W * H + 3), max_size=6)),
            }
        else:
            shape = {
                "type": kind,
                "points": _maybe(
                    draw,
                    draw(
                        st.lists(
                            st.lists(
                                st.one_of(st.integers(-(2**70), 2**70), st.floats(allow_nan=True)),
                                min_size=2,
                                max_size=2,
                            ),
                            max_size=5,
                        )
                    ),
                ),
            }
            if draw(st.booleans()):
                shape["width_px"] = _maybe(draw, draw(st.floats(-1, 300)))
        if draw(st.booleans()):
            shape["erase"] = _maybe(draw, draw(st.booleans()))
        shapes.append({k: _maybe(draw, v) for k, v in shape.items()})
    return {
        "shapes": _maybe(draw, shapes),
        "base": _maybe(draw, draw(st.sampled_from(["empty", "prediction", "label", "x"]))),
    }


FRAME_IDS = st.one_of(st.integers(0, 8), st.sampled_from([2**63 - 1, 2**63, 2**64, 10**40]))
BODIES = st.one_of(
    JSON_VALUES,
    st.fixed_dictionaries({"action": JSON_VALUES | st.sampled_from(["accept", "reject"])}),
    st.fixed_dictionaries({"frame_id": JSON_VALUES | FRAME_IDS}),
    label_bodies(),
)


def _answer(client, method, url, **kwargs):
    response = getattr(client, method)(url, **kwargs)
    assert response.status_code < 500, (url, response.status_code, response.data[:300])
    if response.status_code >= 400:
        assert response.is_json and response.json["error"], (url, response.data[:300])
    return response


@pytest.mark.fuzz
@FUZZ
@given(
    endpoint=st.sampled_from(["decision", "label", "undo"]), frame_id=FRAME_IDS, body=BODIES | st.binary(max_size=40)
)
@example(endpoint="label", frame_id=1, body={"shapes": [{"type": "rle", "size": [H, W], "counts": [-1, 5]}]})
@example(endpoint="undo", frame_id=0, body={"frame_id": 2**63})
@example(endpoint="decision", frame_id=2**63, body={"action": "accept"})
@example(endpoint="decision", frame_id=1, body=b"[" * 100_000)
def test_fuzz_review_api_bodies(fuzz_client, endpoint, frame_id, body):
    url = "/api/undo" if endpoint == "undo" else f"/api/frames/{frame_id}/{endpoint}"
    kwargs = {"data": body} if isinstance(body, bytes) else {"data": json.dumps(body)}
    result_or_clvit_error(_answer, fuzz_client, "post", url, content_type="application/json", headers=POST, **kwargs)


@pytest.mark.fuzz
@FUZZ
@given(
    frame_id=FRAME_IDS,
    path=st.sampled_from(
        ["", "/image", "/image?w={n}", "/overlay/prediction.png?w={n}", "/overlay/label.png", "/overlay/x.png", "list"]
    ),
    n=st.one_of(st.integers(-5, 5000), st.just(2**70)),
    query=st.dictionaries(
        st.sampled_from(["status", "order", "w"]), SAFE_TEXT | st.sampled_from(["all", "name", "labelled,x"])
    ),
)
def test_fuzz_review_api_reads(fuzz_client, frame_id, path, n, query):
    if path == "list":
        url = "/api/frames?" + urlencode(query)
    else:
        url = f"/api/frames/{frame_id}" if path == "" else f"/frames/{frame_id}{path.format(n=n)}"
    result_or_clvit_error(_answer, fuzz_client, "get", url)
