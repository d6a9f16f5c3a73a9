"""Mask files of every kind read by one documented rule (clvit.io.read_mask).

Each mask is a 6x8 frame whose caveline is row 2 alone, written in one file format; the
expected mask is that row, so a reader that takes alpha for colour, reads a palette by colour,
or looks at one channel only gets it wrong.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image

from clvit.errors import ClvitError
from clvit.io import read_mask

H, W = 6, 8


def expected() -> np.ndarray:
    mask = np.zeros((H, W), np.uint8)
    mask[2] = 1
    return mask


def write_cv2(path, array):
    assert cv2.imwrite(str(path), array)
    return path


def test_grey_8_and_16_bit(tmp_path):
    grey = expected() * 255
    assert (read_mask(write_cv2(tmp_path / "g8.png", grey)) == expected()).all()
    deep = expected().astype(np.uint16) * 1  # a 16-bit mask whose caveline is value 1
    assert (read_mask(write_cv2(tmp_path / "g16.png", deep)) == expected()).all()


@pytest.mark.parametrize("channel", [0, 1, 2])
def test_colour_mask_in_any_one_channel(tmp_path, channel):
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[2, :, channel] = 200
    assert (read_mask(write_cv2(tmp_path / f"c{channel}.png", bgr)) == expected()).all()


def test_opaque_rgba_with_black_background_is_not_all_caveline(tmp_path):
    bgra = np.zeros((H, W, 4), np.uint8)
    bgra[..., 3] = 255  # opaque everywhere
    bgra[2, :, :3] = 255  # white line on black
    assert (read_mask(write_cv2(tmp_path / "rgba.png", bgra)) == expected()).all()


def test_transparent_pixels_are_background_whatever_their_colour(tmp_path):
    bgra = np.full((H, W, 4), 255, np.uint8)  # white everywhere ...
    bgra[..., 3] = 0  # ... but transparent
    bgra[2, :, 3] = 255  # except the line
    assert (read_mask(write_cv2(tmp_path / "cut.png", bgra)) == expected()).all()


def test_grey_with_alpha(tmp_path):
    la = np.zeros((H, W, 2), np.uint8)
    la[..., 1] = 255
    la[2, :, 0] = 255
    Image.fromarray(la, "LA").save(tmp_path / "la.png")
    assert (read_mask(tmp_path / "la.png") == expected()).all()


def test_palette_mask_is_read_by_index_not_colour(tmp_path):
    indices = expected().copy()  # index 0 = background, 1 = caveline
    image = Image.fromarray(indices, "P")
    image.putpalette([255, 255, 255, 0, 0, 0] + [0] * (256 * 3 - 6))  # background white, line black
    image.save(tmp_path / "palette.png")
    assert (read_mask(tmp_path / "palette.png") == expected()).all()


def test_broken_palette_png_is_a_clear_error(tmp_path):
    image = Image.fromarray(expected(), "P")
    image.putpalette([0, 0, 0, 255, 255, 255] + [0] * (256 * 3 - 6))
    image.save(tmp_path / "p.png")
    data = (tmp_path / "p.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(ClvitError, match="cut.png"):
        read_mask(tmp_path / "cut.png")
