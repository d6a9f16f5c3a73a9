"""clvit.io beyond masks: atomic writes, image colour order, one-line errors for bad files,
image listing and size parsing, each checked against what the file system or OpenCV says."""

from __future__ import annotations

import json
import os
import re
import stat

import cv2
import numpy as np
import pytest
from PIL import Image

from clvit.errors import ClvitError
from clvit.io import (
    atomic_open,
    list_images,
    parse_size,
    read_image,
    read_mask,
    write_bytes,
    write_image,
    write_json,
    write_text,
)


def test_atomic_open_replaces_the_file_with_the_mode_open_would_give(tmp_path):
    target = tmp_path / "deep" / "er" / "out.txt"  # parents are created
    write_text(target, "first")
    write_text(target, "second")
    assert target.read_text() == "second"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.txt"]  # no temporary left


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "keep.bin"
    write_bytes(target, b"old")
    with pytest.raises(RuntimeError), atomic_open(target, "wb") as f:
        f.write(b"half of the new")
        raise RuntimeError("killed midway")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.bin"]


def test_write_json_is_indented_with_a_final_newline(tmp_path):
    write_json(tmp_path / "a.json", {"b": [1, 2]})
    text = (tmp_path / "a.json").read_text()
    assert text == '{\n  "b": [\n    1,\n    2\n  ]\n}\n'
    assert json.loads(text) == {"b": [1, 2]}


def test_images_are_rgb_in_memory_and_bgr_in_opencv_files(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200  # red
    rgb[0, 0] = (1, 2, 3)
    write_image(tmp_path / "red.png", rgb)
    on_disk = cv2.imread(str(tmp_path / "red.png"), cv2.IMREAD_UNCHANGED)
    assert on_disk.shape == (4, 5, 3) and tuple(on_disk[1, 1]) == (0, 0, 200) and tuple(on_disk[0, 0]) == (3, 2, 1)
    back = read_image(tmp_path / "red.png")
    assert back.dtype == np.uint8 and np.array_equal(back, rgb)
    grey = np.arange(20, dtype=np.uint8).reshape(4, 5)
    write_image(tmp_path / "grey.png", grey)
    assert np.array_equal(cv2.imread(str(tmp_path / "grey.png"), cv2.IMREAD_UNCHANGED), grey)
    assert read_image(tmp_path / "grey.png").shape == (4, 5, 3)  # grey files read as RGB


def test_jpeg_quality_and_a_missing_suffix(tmp_path):
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    write_image(tmp_path / "fine.jpg", noise)
    write_image(tmp_path / "coarse.jpg", noise, jpeg_quality=10)
    assert (tmp_path / "coarse.jpg").stat().st_size < 0.5 * (tmp_path / "fine.jpg").stat().st_size
    write_image(tmp_path / "plain", noise)  # no suffix: PNG
    assert (tmp_path / "plain").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_unknown_suffix_is_a_clvit_error(tmp_path):
    with pytest.raises(ClvitError, match=r"out.xyz: could not encode image"):
        write_image(tmp_path / "out.xyz", np.zeros((4, 4, 3), np.uint8))
    assert not (tmp_path / "out.xyz").exists()


@pytest.mark.parametrize("reader", [read_image, read_mask])
def test_bad_files_give_one_line_errors_naming_the_file(tmp_path, reader):
    with pytest.raises(ClvitError, match=r"missing.png: no such file$"):
        reader(tmp_path / "missing.png")
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(ClvitError, match=r"dir.png: is a folder, expected an image file$"):
        reader(tmp_path / "dir.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ClvitError, match=r"empty.png: file is empty$"):
        reader(tmp_path / "empty.png")
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(ClvitError, match=r"junk.png: not a readable (image|mask image) \(corrupt, truncated"):
        reader(tmp_path / "junk.png")
    too_long = tmp_path / ("x" * 300 + ".png")
    with pytest.raises(ClvitError, match=r"cannot read \(File name too long\)$"):
        reader(too_long)


def test_png_headers_too_short_to_name_a_palette(tmp_path):
    """The colour type is byte 25 of a PNG; a file of 25 bytes has none (not a palette PNG,
    not readable), one of 26 saying 3 is a truncated palette PNG."""
    header = b"\x89PNG\r\n\x1a\n" + b"\x00\x00\x00\x0dIHDR" + b"\x00\x00\x00\x08\x00\x00\x00\x06" + b"\x08"
    assert len(header) == 25
    (tmp_path / "h25.png").write_bytes(header)
    with pytest.raises(ClvitError, match=r"h25.png: not a readable mask image \(corrupt, truncated or unknown"):
        read_mask(tmp_path / "h25.png")
    (tmp_path / "h26.png").write_bytes(header + b"\x03")
    with pytest.raises(ClvitError, match=r"h26.png: not a readable mask image"):
        read_mask(tmp_path / "h26.png")


MASK_FORMATS = [
    "grey.png",
    "grey16.png",
    "grey.bmp",
    "grey.tif",
    "rgb.jpg",
    "rgb16.png",
    "rgba16.png",
    "la.png",
    "palette.png",
    "palette4bit.png",
    "bilevel.png",
]


def write_mask(path, rows_on):
    """A 6x8 mask whose caveline rows are rows_on, in the format the file name says."""
    h, w = 6, 8
    on = np.zeros((h, w), bool)
    on[rows_on] = True
    name = path.name
    if name.startswith("grey16"):
        cv2.imwrite(str(path), on.astype(np.uint16) * 256)  # low byte zero: a reader of 8 bits would miss it
    elif name.startswith("grey"):
        cv2.imwrite(str(path), on.astype(np.uint8) * 255)
    elif name == "rgb.jpg":
        cv2.imwrite(str(path), np.dstack([on.astype(np.uint8) * 255] * 3), [cv2.IMWRITE_JPEG_QUALITY, 100])
    elif name == "rgb16.png":
        bgr = np.zeros((h, w, 3), np.uint16)
        bgr[on, 2] = 512
        cv2.imwrite(str(path), bgr)
    elif name == "rgba16.png":
        bgra = np.zeros((h, w, 4), np.uint16)
        bgra[..., 3] = 65535
        bgra[on, 1] = 300
        cv2.imwrite(str(path), bgra)
    elif name == "la.png":
        Image.fromarray(np.dstack([on.astype(np.uint8) * 255, np.full((h, w), 255, np.uint8)]), "LA").save(path)
    elif name.startswith("palette"):
        image = Image.fromarray(on.astype(np.uint8) * 2, "P")  # index 2 = caveline
        image.putpalette([255, 255, 255] * 2 + [0, 0, 0] + [9, 9, 9] * 253)  # background white
        image.save(path, bits=4) if "4bit" in name else image.save(path)
    elif name == "bilevel.png":
        Image.fromarray(on).convert("1").save(path)
    return on.astype(np.uint8)


@pytest.mark.parametrize("name", MASK_FORMATS)
@pytest.mark.parametrize("rows_on", [[2], [0, 5], []])
def test_every_mask_format_reads_as_0_1_uint8(tmp_path, name, rows_on):
    want = write_mask(tmp_path / name, rows_on)
    got = read_mask(tmp_path / name)
    assert got.dtype == np.uint8 and got.shape == (6, 8)
    np.testing.assert_array_equal(got, want)


def test_list_images_is_sorted_and_filters_by_suffix_in_any_case(tmp_path):
    for name in ["b.png", "a.JPG", "c.jpeg", "d.Tiff", "e.bmp", "f.tif", "notes.txt", "g.png.bak", "h"]:
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "folder.png").mkdir()
    assert [p.name for p in list_images(tmp_path)] == ["a.JPG", "b.png", "c.jpeg", "d.Tiff", "e.bmp", "f.tif"]
    assert list_images(str(tmp_path))[0] == tmp_path / "a.JPG"


@pytest.mark.parametrize("text,size", [("960x540", (960, 540)), ("16X16", (16, 16)), ("1920x1080", (1920, 1080))])
def test_parse_size(text, size):
    assert parse_size(text) == size


@pytest.mark.parametrize(
    "text,why",
    [
        ("15x540", "16 to 8192"),
        ("960x15", "16 to 8192"),
        ("960", "WIDTHxHEIGHT"),
        ("axb", "WIDTHxHEIGHT"),
        ("1x2x3", "WIDTHxHEIGHT"),
        ("960*540", "WIDTHxHEIGHT"),
    ],
)
def test_parse_size_errors_name_the_text(text, why):
    with pytest.raises(ClvitError, match=rf"size {re.escape(repr(text))}.*{why}"):
        parse_size(text)


def test_the_faintest_colour_and_coverage_count(tmp_path):
    """Value 1 in one colour channel is caveline; so is alpha 1 (barely covered) over colour."""
    bgr = np.zeros((6, 8, 3), np.uint8)
    bgr[2, :, 1] = 1
    assert cv2.imwrite(str(tmp_path / "faint.png"), bgr)
    assert read_mask(tmp_path / "faint.png")[:, 0].tolist() == [0, 0, 1, 0, 0, 0]
    bgra = np.full((6, 8, 4), 255, np.uint8)
    bgra[..., 3] = 0
    bgra[4, :, 3] = 1
    assert cv2.imwrite(str(tmp_path / "thin_alpha.png"), bgra)
    assert read_mask(tmp_path / "thin_alpha.png")[:, 0].tolist() == [0, 0, 0, 0, 1, 0]


@pytest.mark.parametrize("suffix", [".jpg", ".jpeg", ".JPG"])
def test_jpeg_quality_is_95_unless_asked_and_applies_to_every_jpeg_suffix(tmp_path, suffix):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    write_image(tmp_path / f"default{suffix}", rgb)
    ok, q95 = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok and (tmp_path / f"default{suffix}").read_bytes() == q95.tobytes()
    write_image(tmp_path / f"q30{suffix}", rgb, jpeg_quality=30)
    ok, q30 = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 30])
    assert (tmp_path / f"q30{suffix}").read_bytes() == q30.tobytes()


def png_header(width: int, height: int) -> bytes:
    """The first bytes of an 8-bit grey PNG of width x height: signature, IHDR and the start of
    an empty IDAT chunk (where Pillow stops reading a header), no pixels."""
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + struct.pack(">I", len(ihdr))
        + b"IHDR"
        + ihdr
        + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
        + struct.pack(">I", 0)
        + b"IDAT"
        + struct.pack(">I", zlib.crc32(b"IDAT"))
    )


def test_check_image_size_hand_computed():
    from clvit.io import MAX_IMAGE_PIXELS, check_image_size

    check_image_size(1, 1, "a.png")
    check_image_size(MAX_IMAGE_PIXELS, 1, "a.png")  # exactly the limit passes
    check_image_size(10_000, 10_000, "a.png")
    for w, h in ((0, 5), (5, 0), (-1, 3)):
        with pytest.raises(ClvitError, match=rf"^a.png: image is {w}x{h} pixels \(empty\)$"):
            check_image_size(w, h, "a.png")
    with pytest.raises(ClvitError, match=r"^m.png: mask is 0x1 pixels"):
        check_image_size(0, 1, "m.png", "mask")
    with pytest.raises(
        ClvitError,
        match=r"^a.png: image claims 10001x10000 pixels, more than the 100,000,000 "
        r"clvit reads \(clvit.io.MAX_IMAGE_PIXELS\)$",
    ):
        check_image_size(10_001, 10_000, "a.png")


def test_image_size_reads_the_header_only(tmp_path):
    from clvit.io import image_size

    write_image(tmp_path / "small.png", np.zeros((3, 7, 3), np.uint8))
    assert image_size(tmp_path / "small.png") == (7, 3)
    assert image_size(str(tmp_path / "small.png")) == (7, 3)
    (tmp_path / "only_header.png").write_bytes(png_header(640, 2))  # no pixel data at all
    assert image_size(tmp_path / "only_header.png") == (640, 2)
    (tmp_path / "big.png").write_bytes(png_header(12_000, 9_000))  # 108 M pixels: over our limit
    with pytest.raises(ClvitError, match=r"big.png: mask claims 12000x9000 pixels, more than the 100,000,000"):
        image_size(tmp_path / "big.png", "mask")
    (tmp_path / "bomb.png").write_bytes(png_header(20_000, 20_000))  # Pillow's own bomb limit
    with pytest.raises(
        ClvitError,
        match=r"bomb.png: image claims more than the 100,000,000 pixels clvit reads "
        r"\(clvit.io.MAX_IMAGE_PIXELS\)$",
    ):
        image_size(tmp_path / "bomb.png")


def test_image_size_errors_name_the_file(tmp_path):
    from clvit.io import image_size

    with pytest.raises(ClvitError, match=r"gone.png: no such file$"):
        image_size(tmp_path / "gone.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ClvitError, match=r"empty.png: file is empty$"):
        image_size(tmp_path / "empty.png")
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(ClvitError, match=r"dir.png: is a folder, expected an image file$"):
        image_size(tmp_path / "dir.png")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(ClvitError, match=r"junk.png: not a readable mask \(corrupt, truncated or unknown format\)$"):
        image_size(tmp_path / "junk.png", "mask")
    with pytest.raises(ClvitError, match=r"junk.png: not a readable image \("):
        image_size(tmp_path / "junk.png")
