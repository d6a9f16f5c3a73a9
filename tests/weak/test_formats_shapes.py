"""Shapes to pixels against references worked out here: a dense brute-force distance for
polylines, hand-counted pixels, hand-encoded COCO RLE strings, and the exact message for each
kind of bad shape."""

from __future__ import annotations

import numpy as np
import pytest

from clvit.errors import ClvitError
from clvit.weak.formats.shapes import (
    MAX_LINE_WIDTH_PX,
    MAX_POINTS_PER_SHAPE,
    MAX_SHAPES,
    decode_rle,
    mask_to_polygons,
    mask_to_rle_shape,
    polyline_pixels,
    render_caveline_mask,
    rle_runs,
    rle_shape_from_runs,
    validate_shapes,
)


def message(call, *args, **kw) -> str:
    with pytest.raises(ClvitError) as e:
        call(*args, **kw)
    return str(e.value)


def brute_force_polyline(points, width_px, width, height):
    """Every pixel centre against every segment, the distance from its parametric nearest point."""
    radius2 = (width_px / 2) ** 2
    ys, xs = np.mgrid[0:height, 0:width] + 0.5
    pts = [np.array(p, float) for p in points]
    pairs = list(zip(pts, pts[1:])) if len(pts) > 1 else [(pts[0], pts[0])]
    out = np.zeros((height, width), bool)
    for a, b in pairs:
        d = b - a
        length2 = float(d @ d)
        t = np.zeros_like(xs) if length2 == 0 else np.clip(((xs - a[0]) * d[0] + (ys - a[1]) * d[1]) / length2, 0, 1)
        out |= np.hypot(xs - (a[0] + t * d[0]), ys - (a[1] + t * d[1])) ** 2 <= radius2 + 1e-9
    return out


def test_polylines_equal_the_brute_force_on_random_strokes():
    rng = np.random.default_rng(7)
    for _ in range(150):
        width, height = (int(v) for v in rng.integers(1, 24, 2))
        n = int(rng.integers(1, 5))
        # ends up to 8 px outside the image, widths from half a pixel to wider than the image
        points = rng.uniform(-8, [width + 8, height + 8], (n, 2)).round(2).tolist()
        width_px = float(rng.choice([0.5, 1, 2, 3, 4.5, rng.uniform(0.5, 30)]))
        got = polyline_pixels(points, width_px, width, height)
        assert got.dtype == bool and got.shape == (height, width)
        assert np.array_equal(got, brute_force_polyline(points, width_px, width, height)), (points, width_px)


def test_polyline_hand_counted_cases():
    # on the boundary y = 2 with width 3 (radius 1.5): centres 0.5 .. 3.5 are within, exactly
    # at the radius for rows 0 and 3
    assert polyline_pixels([[0, 2], [6, 2]], 3, 6, 6)[:, 3].nonzero()[0].tolist() == [0, 1, 2, 3]
    # a dot of diameter 3 at the centre of pixel (2, 2): the pixel and its 4 neighbours
    # (diagonal ones are sqrt 2 = 1.41 px off, also within 1.5); (0, 2) is 2 px off
    dot = polyline_pixels([[2.5, 2.5]], 3, 5, 5)
    assert dot.sum() == 9 and dot[1:4, 1:4].all()
    # a stroke wholly left of the image draws nothing; one ending 1 px past the right edge its
    # round cap only on the last column
    assert not polyline_pixels([[-10, 2], [-3, 2]], 4, 5, 5).any()
    assert polyline_pixels([[6.0, 2.5]], 4, 5, 5)[:, 4].nonzero()[0].tolist() == [1, 2, 3]  # 1.5 px off: dy <= 1.32
    # the last of three points counts: a bend down
    bend = polyline_pixels([[0.5, 0.5], [4.5, 0.5], [4.5, 4.5]], 1, 6, 6)
    assert bend[0, :5].all() and bend[:5, 4].all() and bend.sum() == 9


def test_render_draws_in_order_erases_and_starts_from_a_base():
    line = {"type": "polyline", "points": [[0, 1.5], [6, 1.5]], "width_px": 1}
    erase = {"type": "polyline", "points": [[2.5, 0], [2.5, 4]], "width_px": 1, "erase": True}
    mask = render_caveline_mask([line, erase], 6, 4)
    assert mask.dtype == np.uint8 and mask[1].tolist() == [1, 1, 0, 1, 1, 1] and mask.sum() == 5
    mask = render_caveline_mask([erase, line], 6, 4)  # drawn after the eraser: whole
    assert mask[1].tolist() == [1] * 6 and mask.sum() == 6
    base = np.zeros((4, 6), np.uint8)
    base[3, 0] = 255
    mask = render_caveline_mask([erase], 6, 4, base=base)
    assert mask.tolist() == [[0] * 6, [0] * 6, [0] * 6, [1, 0, 0, 0, 0, 0]]  # 255 is caveline, stored as 1
    assert mask.dtype == np.uint8
    assert message(render_caveline_mask, [], 6, 4, base=np.zeros((6, 4))) == "base mask is 4x6, expected 6x4"
    default = render_caveline_mask([{"type": "polyline", "points": [[0, 5.5], [10, 5.5]]}], 10, 10)
    assert default[:, 4].nonzero()[0].tolist() == [3, 4, 5, 6, 7]  # 5 px, the default width
    assert message(render_caveline_mask, [{"type": "circle"}], 6, 4) == (
        "shape type 'circle': expected one of polyline, polygon, rle"
    )


def test_polygon_and_rle_shapes_render_their_pixels():
    tri = render_caveline_mask([{"type": "polygon", "points": [[0, 0], [4, 0], [0, 4]]}], 5, 5)
    assert tri.dtype == np.uint8 and tri[0, 0] == 1 and tri[4, 4] == 0 and tri.max() == 1
    rle = render_caveline_mask([{"type": "rle", "size": [4, 5], "counts": "91:"}], 5, 4)
    assert [index.tolist() for index in rle.nonzero()] == [[1], [2]]  # "91:": row 1, column 2 (see below)


def test_rle_strings_encoded_by_hand():
    # pixel (row 1, column 2) of 5x4, down the columns: index 2 * 4 + 1 = 9 -> runs 9, 1, 10
    mask = np.zeros((4, 5), np.uint8)
    mask[1, 2] = 200
    assert mask_to_rle_shape(mask) == {"type": "rle", "size": [4, 5], "counts": "91:"}
    assert rle_shape_from_runs([9, 1, 10], 5, 4) == {"type": "rle", "size": [4, 5], "counts": "91:"}
    assert np.array_equal(decode_rle({"size": [4, 5], "counts": "91:"}, 5, 4), (mask > 0).astype(np.uint8))
    assert decode_rle({"size": [4, 5], "counts": [9, 1, 10]}, 5, 4).dtype == np.uint8
    assert message(decode_rle, {"size": [5, 4], "counts": [20]}, 5, 4) == (
        "RLE of size [5, 4] on an image of 5x4 (expected [4, 5])"
    )


@pytest.mark.parametrize(
    "counts,problem",
    [
        ([1, True], "counts must be whole numbers"),
        ([1.0, 3], "counts must be whole numbers"),
        ({"a": 1}, "counts must be a COCO RLE string or a list of run lengths"),
        (None, "counts must be a COCO RLE string or a list of run lengths"),
        ([5, -1], "a run length is negative or longer than the image"),
        ([5], "a run length is negative or longer than the image"),
        ([1, 2], "run lengths add up to 3, expected 4 (= 2x2)"),
        ("", "run lengths add up to 0, expected 4 (= 2x2)"),
        ("é", "compressed counts must be ASCII"),
        ("p", "compressed counts hold a character outside '0'..'o'"),  # 112 - 48 = 64
        ("/", "compressed counts hold a character outside '0'..'o'"),  # 47 - 48 = -1
        ("4_", "compressed counts end in the middle of a number"),
        ("_" * 12 + "0", "compressed counts hold a number of more than 12 groups"),
        # "o" * 11 + "?": 31 (1 + 32 + ... + 32^10) + 15 * 32^11 = 2^59 - 1, one of 32 numbers: over 2^63 / 32
        ("o" * 11 + "?" + "0" * 31, "compressed counts hold a number too large for any image"),
    ],
)
def test_rle_counts_damage_is_named(counts, problem):
    assert message(rle_runs, counts, 2, 2, "at") == f"at: {problem}"


def test_run_lists_at_their_bounds():
    assert rle_runs([4], 2, 2).tolist() == [4]  # one run: the whole image
    assert rle_runs([0, 4], 2, 2).tolist() == [0, 4]  # starts with caveline
    assert message(rle_runs, [1], 2, 2) == "RLE: run lengths add up to 1, expected 4 (= 2x2)"
    assert message(validate_shapes, 3, 4, 4) == "shapes: expected a list of at most 5000 shapes"


def test_rle_numbers_at_the_overflow_guard():
    # 12 groups hold at most 2^59 - 1 ("o" * 11 + "?") and at least -2^59 ("P" * 11 + "@": low bits
    # 0, continued; then 0x10, the sign). With 16 numbers the guard is (2^63 - 1) // 16 = 2^59 - 1:
    # the first passes it (and is then a run longer than the image), the second does not.
    assert (
        message(rle_runs, "o" * 11 + "?" + "0" * 15, 2, 2) == "RLE: a run length is negative or longer than the image"
    )
    assert (
        message(rle_runs, "P" * 11 + "@" + "0" * 15, 2, 2)
        == "RLE: compressed counts hold a number too large for any image"
    )


def test_a_segment_shorter_than_a_pixel_is_a_segment_not_a_dot():
    # from (1.0, 1.5) to (1.5, 1.5), 0.5 px wide: its end is the centre of pixel (1, 1), 0.5 px
    # from its start
    assert polyline_pixels([[1.0, 1.5], [1.5, 1.5]], 0.5, 3, 3).nonzero() == (np.array([1]), np.array([1]))


def test_rle_strings_at_the_edges_of_the_alphabet_and_group_limit():
    # "o" (111) is 63: low bits 31, continued; then "0": 31
    assert rle_runs("o0", 31, 1).tolist() == [31]
    assert rle_runs(b"22", 2, 2).tolist() == [2, 2]  # bytes as well as str
    # 12 groups are allowed: "_" * 11 then "0" is 15 + 15*32 + ... + 15*32^10
    value = sum(15 << (5 * k) for k in range(11))
    assert rle_runs("_" * 11 + "0", value, 1).tolist() == [value]


def test_validate_shapes_normalises_what_it_keeps():
    shapes = validate_shapes(
        [
            {"type": "polyline", "points": [[1, 2]], "width_px": 3},
            {"type": "rle", "size": [2, 2], "counts": [1, 3], "erase": True},
            {"type": "polygon", "points": [(0, 0), [4, 0], [0, 4.5]], "erase": True, "colour": "red"},
            {"type": "polyline", "points": [[1, 1]]},
        ],
        2,
        2,
    )
    assert shapes == [
        {"type": "polyline", "points": [[1.0, 2.0]], "erase": False, "width_px": 3.0},
        {"type": "rle", "size": [2, 2], "counts": "13", "erase": True},
        {"type": "polygon", "points": [[0.0, 0.0], [4.0, 0.0], [0.0, 4.5]], "erase": True},
        {"type": "polyline", "points": [[1.0, 1.0]], "erase": False, "width_px": 5.0},  # the default width
    ]
    assert isinstance(shapes[0]["width_px"], float) and isinstance(shapes[0]["points"][0][0], float)
    edge = validate_shapes([{"type": "polyline", "points": [[-40, 40]], "width_px": 0.5}], 10, 4)  # margin 4 * 10
    assert edge[0]["points"] == [[-40.0, 40.0]] and edge[0]["width_px"] == 0.5
    assert validate_shapes([{"type": "polyline", "points": [[0, 0]], "width_px": MAX_LINE_WIDTH_PX}], 4, 4)
    assert len(validate_shapes([{"type": "polyline", "points": [[0, 0]] * MAX_POINTS_PER_SHAPE}], 4, 4)) == 1
    assert len(validate_shapes([{"type": "polyline", "points": [[0, 0]]}] * MAX_SHAPES, 4, 4)) == MAX_SHAPES


@pytest.mark.parametrize(
    "shapes,problem",
    [
        ({"type": "polyline"}, "s: expected a list of at most 5000 shapes"),
        ([{"type": "polyline", "points": [[0, 0]]}] * (MAX_SHAPES + 1), "s: expected a list of at most 5000 shapes"),
        ([3], "s[0]: expected an object"),
        (
            [{"type": "polyline", "points": [[0, 0]]}, {"type": "box"}],
            "s[1]: type 'box', expected one of polyline, polygon, rle",
        ),
        ([{"type": "polyline", "points": [[0, 0]], "erase": 1}], "s[0]: erase must be true or false"),
        ([{"type": "rle", "size": [4, 2], "counts": [8]}], "s[0]: size must be [2, 4]"),
        ([{"type": "rle", "size": [2, 4], "counts": [7]}], "s[0]: run lengths add up to 7, expected 8 (= 4x2)"),
        ([{"type": "polyline", "points": []}], "s[0]: points must be a list of 1 to 20000 [x, y] pairs"),
        ([{"type": "polyline", "points": "0,0"}], "s[0]: points must be a list of 1 to 20000 [x, y] pairs"),
        ([{"type": "polygon", "points": [[0, 0], [1, 1]]}], "s[0]: points must be a list of 3 to 20000 [x, y] pairs"),
        (
            [{"type": "polyline", "points": [[0, 0]] * (MAX_POINTS_PER_SHAPE + 1)}],
            "s[0]: points must be a list of 1 to 20000 [x, y] pairs",
        ),
        (
            [{"type": "polyline", "points": [[0, 0, 0]]}],
            "s[0]: bad point [0, 0, 0] (expected [x, y] numbers in pixels)",
        ),
        (
            [{"type": "polyline", "points": [[0] * 14]}],  # its repr is 42 characters: the first 40 shown
            "s[0]: bad point " + "[" + "0, " * 13 + " (expected [x, y] numbers in pixels)",
        ),
        (
            [{"type": "polyline", "points": [[True, 0]]}],
            "s[0]: bad point [True, 0] (expected [x, y] numbers in pixels)",
        ),
        ([{"type": "polyline", "points": ["ab"]}], "s[0]: bad point 'ab' (expected [x, y] numbers in pixels)"),
        ([{"type": "polyline", "points": [[0, "1"]]}], "s[0]: bad point [0, '1'] (expected [x, y] numbers in pixels)"),
        (
            [{"type": "polyline", "points": [[16.5, 0]]}],
            "s[0]: bad point [16.5, 0] (expected [x, y] numbers in pixels)",
        ),
        (
            [{"type": "polyline", "points": [[0, -16.5]]}],
            "s[0]: bad point [0, -16.5] (expected [x, y] numbers in pixels)",
        ),
        (
            [{"type": "polyline", "points": [[0, 1e308 * 10]]}],
            "s[0]: bad point [0, inf] (expected [x, y] numbers in pixels)",
        ),
        ([{"type": "polyline", "points": [[0, 0]], "width_px": 0.4}], "s[0]: width_px must be a number in [0.5, 200]"),
        (
            [{"type": "polyline", "points": [[0, 0]], "width_px": 200.5}],
            "s[0]: width_px must be a number in [0.5, 200]",
        ),
        ([{"type": "polyline", "points": [[0, 0]], "width_px": True}], "s[0]: width_px must be a number in [0.5, 200]"),
        ([{"type": "polyline", "points": [[0, 0]], "width_px": "3"}], "s[0]: width_px must be a number in [0.5, 200]"),
    ],
)
def test_bad_shapes_are_named(shapes, problem):
    assert message(validate_shapes, shapes, 4, 2, "s") == problem  # margin: 4 * max(4, 2) = 16 px


def test_polygons_of_a_mask_trace_the_pixel_edges():
    mask = np.zeros((4, 5), np.uint8)
    mask[1, 2] = 9
    [square] = mask_to_polygons(mask)
    assert sorted(map(tuple, square)) == [(2.0, 1.0), (2.0, 2.0), (3.0, 1.0), (3.0, 2.0)]  # area 1: kept
    assert mask_to_polygons(mask, min_area_px=1.5) == []
    block = np.zeros((6, 6), np.uint8)
    block[1:4, 2:5] = 1  # 3x3 at x 2..4, y 1..3: corners (2, 1) and (5, 4)
    [outline] = mask_to_polygons(block)
    xs, ys = zip(*outline)
    assert (min(xs), max(xs), min(ys), max(ys)) == (2.0, 5.0, 1.0, 4.0)
    assert np.array_equal(render_caveline_mask([{"type": "polygon", "points": outline}], 6, 6), block)
    assert mask_to_polygons(np.zeros((3, 3))) == []
