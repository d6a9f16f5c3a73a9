"""`clvit.lines` against hand computations and properties: random lines are recovered within
stated bounds, thresholds scale as documented, and each pipeline step does exactly what its
docstring says at its boundaries."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import clvit.lines as lines_module
from clvit.lines import (
    LineParams,
    _fit_segment,
    _near_duplicate,
    _point_segment_distance_px,
    acute_angle_deg,
    clean_mask,
    detect_lines,
    find_segments,
    line_angle_deg,
    line_offset_px,
    merge_segments,
    segment_distance_px,
    vote_lines,
)


def draw(shape, angle_deg, offset_px, thickness_px, value=1):
    """The infinite line at angle_deg whose signed distance from the centre is offset_px, drawn
    by OpenCV: the centre point minus offset * n, n = (-sin a, cos a), spanning the frame."""
    h, w = shape
    a = math.radians(angle_deg)
    d, n = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    p = np.array([w / 2, h / 2]) - offset_px * n
    start, end = p - 3 * max(w, h) * d, p + 3 * max(w, h) * d
    mask = np.zeros(shape, np.float32 if isinstance(value, float) else np.uint8)
    fixed = lambda q: (round(q[0] * 16), round(q[1] * 16))
    cv2.line(mask, fixed(start), fixed(end), value, thickness_px, cv2.LINE_8, shift=4)
    return mask


def same_line_error(line, angle_deg, offset_px):
    """(angle error in deg, offset error in px) treating the line as undirected: a line at
    angle a + 180 is the same line with its offset's sign flipped."""
    angle_err = float(acute_angle_deg(line.angle_deg, angle_deg))
    flipped = abs(line.angle_deg - angle_deg) > 90
    return angle_err, abs(line.offset_px - (-offset_px if flipped else offset_px))


# --- properties -----------------------------------------------------------------------


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    angle_deg=st.floats(0.0, 179.9),
    offset_frac=st.floats(-0.35, 0.35),
    thickness_px=st.integers(2, 4),
    size=st.sampled_from([(540, 960), (270, 480), (360, 640), (480, 480)]),
)
def test_a_random_line_is_recovered(angle_deg, offset_frac, thickness_px, size):
    """Lines 2..4 px thick as OpenCV draws them (up to 6 px wide; at 7 px, the working copy's
    blob width, an axis-aligned line is cut out as a blob). Bounds: angle within 1 deg, offset within 2 px + 0.2 % of the diagonal (the working copy
    is at most 480 px on its longest side, so a 960 px mask loses half a pixel), a single
    line, and (x1, y1) -> (x2, y2) along (cos angle, sin angle)."""
    h, w = size
    offset_px = offset_frac * min(w, h)
    mask = draw(size, angle_deg, offset_px, thickness_px)
    result = detect_lines(mask)
    assert result.dominant is not None and len(result.lines) == 1
    line = result.dominant
    angle_err, offset_err = same_line_error(line, angle_deg, offset_px)
    assert angle_err < 1.0 and offset_err < 2.0 + 0.002 * math.hypot(w, h), (line, angle_deg, offset_px)
    assert 0.0 <= line.angle_deg < 180.0
    a = math.radians(line.angle_deg)
    assert (line.x2 - line.x1) * math.cos(a) + (line.y2 - line.y1) * math.sin(a) > 0
    assert line.angle_deg == pytest.approx(line_angle_deg(line.x1, line.y1, line.x2, line.y2))
    assert line.offset_px == pytest.approx(line_offset_px(line.x1, line.y1, line.angle_deg, w, h))


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    y=st.integers(3, 266),
    thickness_px=st.integers(1, 5),
    x0=st.integers(0, 60),
    x1=st.integers(420, 479),
    tilt_px=st.integers(-2, 2),
)
def test_near_horizontal_lines_run_along_their_angle(y, thickness_px, x0, x1, tilt_px):
    """Near 0/180 deg the refit's angle and the direction of its endpoints are easily at odds;
    the endpoints must still run along (cos angle, sin angle)."""
    mask = np.zeros((270, 480), np.uint8)
    cv2.line(mask, (x0, y), (x1, y + tilt_px), 1, thickness_px)
    line = detect_lines(mask).dominant
    assume(line is not None)
    a = math.radians(line.angle_deg)
    assert (line.x2 - line.x1) * math.cos(a) + (line.y2 - line.y1) * math.sin(a) > 0
    assert 0.0 <= line.angle_deg < 180.0


# --- hand computations ----------------------------------------------------------------


@pytest.mark.parametrize("dy", [-1e-300, -1.2e-38, -1e-17, 1e-17, 0.0])
def test_nearly_horizontal_angles_stay_in_range_whichever_way_the_points_come(dy):
    """atan2 of a tiny negative rise gives a tiny negative angle, and -1e-30 % 180 rounds to
    180.0: out of [0, 180), and the offset of that 'line at 180' has the opposite sign of the
    same line at 0 (found by the endpoint-order property in test_navigation_properties)."""
    forward, backward = line_angle_deg(-1.0, 0.0, 0.0, dy), line_angle_deg(0.0, dy, -1.0, 0.0)
    assert 0.0 <= forward < 180.0 and 0.0 <= backward < 180.0
    assert acute_angle_deg(forward, backward) < 1e-9
    assert line_offset_px(-1.0, 0.0, forward, 960, 540) == pytest.approx(line_offset_px(0.0, dy, backward, 960, 540))


def test_thresholds_scaled_to_hand_computed_sizes():
    """scale = diagonal / 1101.45 (the diagonal of 960x540): 0.5 at 480x270, 2 at 1920x1080,
    0.1 at 96x54. Lengths scale linearly, the band/collinear/gap/NMS widths keep floors
    (2, 3, 2, 6 px), the Hough threshold keeps 5, and min_votes (an area) scales with the
    square, floored at 20 px."""
    p = LineParams()
    half, double, tenth = p.scaled_to(480, 270), p.scaled_to(1920, 1080), p.scaled_to(96, 54)
    assert half.min_segment_length_px == pytest.approx(12.5) and double.min_segment_length_px == pytest.approx(50)
    assert half.min_votes_px == pytest.approx(150 * 0.25) and double.min_votes_px == pytest.approx(600)
    assert tenth.min_votes_px == pytest.approx(20.0)  # 150 * 0.01 = 1.5 is under the floor
    assert half.vote_band_px == pytest.approx(2.0) and double.vote_band_px == pytest.approx(8.0)
    assert tenth.vote_band_px == 2.0 and tenth.merge_collinear_px == 3.0
    assert tenth.max_segment_gap_px == 2.0 and tenth.nms_distance_px == 6.0
    assert half.merge_collinear_px == pytest.approx(4.0) and half.nms_distance_px == pytest.approx(20.0)
    assert half.hough_votes == 12 and double.hough_votes == 50 and tenth.hough_votes == 5
    assert half.max_line_width_px == pytest.approx(7.0) and double.merge_distance_px == pytest.approx(300)
    for scaled in (half, double, tenth):  # neither the working size nor angles scale
        assert scaled.working_max_side_px == 480 and scaled.merge_angle_deg == 6.0 and scaled.nms_angle_deg == 12.0
        assert scaled.probability_threshold == 0.5 and scaled.max_lines == 8


@pytest.mark.parametrize("size", [(540, 960), (270, 480), (160, 200)])
def test_votes_are_mask_pixels_at_the_input_resolution(size):
    """A clean band of 4 columns (inside the vote band of +-2 px): its votes are the number of
    caveline pixels of the mask the caller gave (4 * height), whatever working copy the
    pipeline used (960 px wide: half size; the band starts on an even column so that halving
    does not widen it). Its columns are W/2 - 44 .. W/2 - 41, centred 42.5 px left of the
    centre: offset -42.5."""
    h, w = size
    mask = np.zeros(size, np.uint8)
    mask[:, w // 2 - 44 : w // 2 - 40] = 1
    line = detect_lines(mask).dominant
    assert line.votes == pytest.approx(mask.sum(), rel=0.1)  # Hough's segment may stop short of the ends
    assert line.offset_px == pytest.approx(-42.5, abs=0.6)
    assert line.y1 == pytest.approx(0.0, abs=1.0) and line.y2 == pytest.approx(h - 1, abs=1.0)


def test_min_votes_is_an_area_scaled_with_the_square_of_the_size():
    """At 960x540 the support needed is 150 px of the input mask, whatever the working copy
    (480x270, where it is 37.5 px). A 2 px wide stroke 100 px long (200 px) is a line, one
    60 px long (120 px) is not; a linear scaling (75 working px = 300 input px) would lose both."""
    mask = np.zeros((540, 960), np.uint8)
    mask[200:202, 300:400] = 1
    found = detect_lines(mask)
    assert found.dominant is not None and found.dominant.votes == pytest.approx(200, rel=0.2)
    mask[:] = 0
    mask[200:202, 300:360] = 1
    short = detect_lines(mask)
    assert short.dominant is None and short.lines == [] and (short.width, short.height) == (960, 540)


def test_a_one_pixel_line_of_value_one_survives_the_working_copy():
    """Area-averaging a 1 px line of value 1 to half size gives 0.5, which rounds to 0 in uint8:
    binary masks are thresholded after the resize so thin lines stay."""
    mask = np.zeros((540, 960), np.uint8)
    mask[:, 401] = 1
    line = detect_lines(mask).dominant
    assert line is not None and line.offset_px == pytest.approx(-79.0, abs=0.6)


def test_working_copy_size_and_area_interpolation(monkeypatch):
    """Masks at most working_max_side_px long are used as they are; larger ones are area-averaged
    to that longest side (a probability map 1440x810 becomes the 3x3 block means at 480x270)."""
    seen = []
    real_resize = cv2.resize

    def recording_resize(src, dsize, *args, **kwargs):
        out = real_resize(src, dsize, *args, **kwargs)
        seen.append((src, out))
        return out

    monkeypatch.setattr(lines_module.cv2, "resize", recording_resize)
    detect_lines(draw((270, 480), 80.0, 10.0, 3))
    detect_lines(draw((180, 320), 80.0, 10.0, 3))
    assert seen == []
    rng = np.random.default_rng(0)
    prob = (0.4 * rng.random((810, 1440))).astype(np.float32)  # all under the threshold
    detect_lines(prob)
    ((_, out),) = seen
    assert out.shape == (270, 480)
    np.testing.assert_allclose(out, prob.reshape(270, 3, 480, 3).mean(axis=(1, 3)), atol=1e-5)
    seen.clear()
    detect_lines(np.zeros((1000, 2), np.uint8))  # 2 * 0.48 rounds to 1 column, not 2
    detect_lines(np.zeros((2, 1000), np.uint8))  # and to 1 row
    assert seen[0][1].shape == (480, 1) and seen[1][1].shape == (1, 480)


def test_pixel_centres_map_back_to_the_input():
    """A 5 px band at columns 398..402 is centred on x = 400; the working copy (half size) sees
    columns 199..201, whose centres map back by (i + 0.5) * 2 - 0.5 to the band's centre within
    the half pixel that halving loses."""
    mask = np.zeros((540, 960), np.uint8)
    mask[:, 398:403] = 1
    line = detect_lines(mask).dominant
    assert line.x1 == pytest.approx(400.0, abs=0.6) and line.x2 == pytest.approx(400.0, abs=0.6)
    assert line.x1 == pytest.approx(line.x2, abs=1e-6)


def test_endpoints_span_the_drawn_extent_of_a_slanted_segment():
    mask = np.zeros((270, 480), np.uint8)
    cv2.line(mask, (100, 40), (300, 200), 1, 3)
    line = detect_lines(mask).dominant
    start, end = sorted([(line.x1, line.y1), (line.x2, line.y2)])
    assert start == pytest.approx((100, 40), abs=2.0) and end == pytest.approx((300, 200), abs=2.0)
    assert line.angle_deg == pytest.approx(math.degrees(math.atan2(160, 200)), abs=0.5)


def test_probability_map_threshold_is_strict_and_weights_are_clipped():
    exactly_half = draw((270, 480), 70.0, 0.0, 4, value=0.5)
    assert detect_lines(exactly_half).dominant is None  # p > 0.5, not >=
    ones = detect_lines(draw((270, 480), 70.0, 0.0, 4, value=1.0)).dominant
    over = detect_lines(draw((270, 480), 70.0, 0.0, 4, value=3.0)).dominant  # clipped to 1
    assert over.votes == pytest.approx(ones.votes)
    faint = detect_lines(draw((270, 480), 70.0, 0.0, 4, value=0.75)).dominant  # weights are probabilities
    assert faint.votes == pytest.approx(0.75 * ones.votes, rel=1e-6)


def test_a_binary_mask_ignores_the_probability_threshold():
    mask = draw((270, 480), 100.0, 20.0, 3)
    line = detect_lines(mask, LineParams(probability_threshold=1.0)).dominant
    assert line is not None and same_line_error(line, 100.0, 20.0)[1] < 2.0


def test_clean_mask_cuts_blobs_with_a_one_pixel_rim_and_keeps_lines_up_to_the_width():
    """With max_line_width_px 14 the opening kernel is 15x15: a 14 px wide stroke stays, a 20x20
    square goes together with a 1 px rim (3x3 dilation), so the horizontal line through it
    keeps every pixel more than 1 px from the square."""
    mask = np.zeros((60, 100), np.uint8)
    mask[:, 5:19] = 1  # 14 px wide stroke
    mask[20:40, 50:70] = 1  # the blob
    mask[29:32, 30:90] = 1  # a 3 px line through it
    binary, weights = clean_mask(mask, LineParams())
    expected = mask.copy()
    expected[19:41, 49:71] = 0
    assert binary.dtype == np.uint8 and set(np.unique(binary)) == {0, 255}
    np.testing.assert_array_equal(binary > 0, expected > 0)
    np.testing.assert_array_equal(weights, (mask > 0).astype(np.float32))  # weights before the cut


def test_point_segment_distance_hand_computed():
    # a segment shorter than a pixel is still a segment: (0.5, 1) is 1 px above its end (0.5, 0)
    assert _point_segment_distance_px(0.5, 1.0, 0.0, 0.0, 0.5, 0.0) == pytest.approx(1.0)
    assert _point_segment_distance_px(3.0, 4.0, 0.0, 0.0, 0.0, 0.0) == pytest.approx(5.0)  # a point
    assert _point_segment_distance_px(5.0, 3.0, 0.0, 0.0, 10.0, 0.0) == pytest.approx(3.0)
    assert _point_segment_distance_px(13.0, 4.0, 0.0, 0.0, 10.0, 0.0) == pytest.approx(5.0)


def test_fit_segment_is_the_weighted_centroid_and_principal_axis():
    xs, ys = np.array([0.0, 2.0, 10.0]), np.array([0.0, 0.0, 0.0])
    seg, angle = _fit_segment(xs, ys, np.array([0.1, 0.1, 0.0]))  # weights summing under 1
    assert angle == pytest.approx(0.0) and seg == pytest.approx([0.0, 0.0, 10.0, 0.0])
    xs, ys = np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.0, 1.0, 2.0, 3.0])
    seg, angle = _fit_segment(xs, ys, np.full(4, 0.2))
    assert angle == pytest.approx(45.0) and seg == pytest.approx([0.0, 0.0, 3.0, 3.0])
    # the corners of a 4x2 rectangle, equal weights summing to 0.4: centre (2, 2), axis along x
    seg, angle = _fit_segment(np.array([0.0, 4.0, 0.0, 4.0]), np.array([1.0, 1.0, 3.0, 3.0]), np.full(4, 0.1))
    assert angle == pytest.approx(0.0) and seg == pytest.approx([0.0, 2.0, 4.0, 2.0])


def test_acute_angle_of_any_two_directions():
    assert acute_angle_deg(350.0, 10.0) == pytest.approx(20.0)
    assert acute_angle_deg(-170.0, 10.0) == pytest.approx(0.0)
    assert acute_angle_deg(0.0, 90.0) == pytest.approx(90.0)
    np.testing.assert_allclose(acute_angle_deg(np.array([0.0, 30.0]), np.array([179.0, 200.0])), [1.0, 10.0])


def test_merge_thresholds_are_strict():
    """Merge needs angle < merge_angle_deg, distance < merge_distance_px and collinearity <
    merge_collinear_px; at each threshold exactly, the pair stays apart."""
    p = LineParams()
    assert len(merge_segments(np.array([[0, 0, 100, 0], [250, 0, 400, 0]], float), p)) == 2  # 150 px gap
    assert len(merge_segments(np.array([[0, 0, 100, 0], [249, 0, 400, 0]], float), p)) == 1
    assert len(merge_segments(np.array([[0, 0, 100, 0], [120, 8, 220, 8]], float), p)) == 2  # 8 px apart
    assert len(merge_segments(np.array([[0, 0, 100, 0], [120, 7, 220, 7]], float), p)) == 1
    wide = LineParams(merge_angle_deg=45.0, merge_collinear_px=1000.0)
    assert len(merge_segments(np.array([[0, 0, 100, 0], [110, 0, 160, 50]], float), wide)) == 2  # 45 deg
    assert len(merge_segments(np.array([[0, 0, 100, 0], [110, 0, 160, 49]], float), wide)) == 1


def test_near_duplicate_thresholds_are_strict_and_use_the_midpoint():
    p = LineParams(nms_angle_deg=45.0, nms_distance_px=40.0)
    stronger = np.array([0.0, 0.0, 100.0, 0.0])
    assert not _near_duplicate(np.array([0.0, 40.0, 100.0, 40.0]), stronger, p)  # 40 px: not < 40
    assert _near_duplicate(np.array([0.0, 39.0, 100.0, 39.0]), stronger, p)
    assert not _near_duplicate(np.array([0.0, 0.0, 10.0, 10.0]), stronger, p)  # 45 deg: not < 45
    # the midpoint of (0, 30) - (100, 50) is (50, 40): 40 px away (not the 26.7 of a wrong mean)
    assert not _near_duplicate(np.array([0.0, 30.0, 100.0, 50.0]), stronger, p)
    assert _near_duplicate(np.array([0.0, 20.0, 100.0, 50.0]), stronger, p)  # midpoint 35 px


def test_empty_result_keeps_the_input_size():
    result = detect_lines(np.zeros((50, 70), np.uint8))
    assert (result.width, result.height, result.dominant, result.lines) == (70, 50, None, [])
    assert result.to_dict() == {"width": 70, "height": 50, "dominant": None, "lines": []}


def brute_segment_distance(a, b, samples=801):
    """Smallest distance between densely sampled points of two segments."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    pa = a[:2] + t * (a[2:] - a[:2])
    pb = b[:2] + t * (b[2:] - b[:2])
    return float(np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)).min())


coords = st.integers(0, 20).map(float)


@settings(max_examples=80, deadline=None, derandomize=True)
@given(st.lists(coords, min_size=8, max_size=8))
def test_segment_distance_equals_a_dense_brute_force(values):
    a, b = np.array(values[:4]), np.array(values[4:])
    assume(np.hypot(*(a[2:] - a[:2])) > 0 and np.hypot(*(b[2:] - b[:2])) > 0)
    got = segment_distance_px(a[None], b[None])[0, 0]
    # sampling 801 points of segments at most 28.3 px long misses the true nearest pair by
    # at most half a step along each: under 0.04 px
    assert got == pytest.approx(brute_segment_distance(a, b), abs=0.04)
    assert segment_distance_px(b[None], a[None])[0, 0] == pytest.approx(got)


def test_segment_distance_hand_computed_cases():
    a = np.array([[0.0, 0.0, 10.0, 0.0]])
    cases = [
        ([2, -3, 8, 3], 0.0),  # crossing at a slant
        ([20, 0, 30, 0], 10.0),  # collinear, apart: not a crossing
        ([3, 2, 7, 2], 2.0),  # parallel above
        ([13, 4, 16, 8], 5.0),
    ]  # (13, 4) is 5 px from (10, 0)
    for b, want in cases:
        assert segment_distance_px(a, np.array([b], float))[0, 0] == pytest.approx(want), b


def test_find_segments_shape_and_gap_bridging():
    p = LineParams()
    empty = find_segments(np.zeros((50, 80), np.uint8), p)
    assert empty.shape == (0, 4) and empty.dtype == np.float64
    dashed = np.zeros((50, 200), np.uint8)
    for x0 in range(10, 190, 12):  # 8 px dashes, 4 px gaps: under max_segment_gap_px = 8
        dashed[25, x0 : x0 + 8] = 255
    segments = find_segments(dashed, p)
    assert segments.ndim == 2 and segments.shape[1] == 4 and segments.dtype == np.float64
    longest = np.hypot(segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1]).max()
    assert longest > 150  # bridged into one long segment, not 15 dashes


def test_vote_lines_keeps_the_strongest_skips_duplicates_and_never_lends_pixels():
    """Pixels: A (y = 0, x 0..99, 100 px), its shadow A' (y = 3, x 0..59, 60 px), B (y = 50,
    x 0..39, 40 px), and C (x = 80, y 10..20, 11 px) which also crosses A's pixels at x 79..81.
    Band 1 px, NMS 12 deg / 10 px, min 12 votes: A wins, A' is A's near-duplicate and is skipped
    (the search goes on), B is kept, and C has 11 votes of its own: A's 3 are A's."""
    pts = (
        [(x, 0) for x in range(100)]
        + [(x, 3) for x in range(60)]
        + [(x, 50) for x in range(40)]
        + [(80, y) for y in range(10, 21)]
    )
    xs, ys = (np.array(v, float) for v in zip(*pts))
    segments = np.array([[0, 0, 99, 0], [0, 3, 59, 3], [0, 50, 39, 50], [80, -20, 80, 20]], float)
    p = LineParams(vote_band_px=1.0, nms_angle_deg=12.0, nms_distance_px=10.0, min_votes_px=12.0)
    kept = vote_lines(segments, xs, ys, np.ones(len(xs)), p)
    assert [list(seg) for seg, _, _ in kept] == [list(segments[0]), list(segments[2])]
    assert [votes for _, votes, _ in kept] == [100.0, 40.0]
    assert kept[0][2].sum() == 100  # A's band: its own pixels (C's segment crosses three of them)
    exactly = LineParams(vote_band_px=1.0, nms_angle_deg=12.0, nms_distance_px=10.0, min_votes_px=40.0)
    assert len(vote_lines(segments, xs, ys, np.ones(len(xs)), exactly)) == 2  # 40 votes meet a minimum of 40


def test_at_most_max_lines_survive():
    mask = np.zeros((270, 480), np.uint8)
    for x in range(30, 480, 45):  # ten separate vertical lines
        mask[:, x : x + 3] = 1
    assert len(detect_lines(mask, LineParams(max_lines=3)).lines) == 3
    assert len(detect_lines(mask).lines) == 8  # the default


def test_line_to_dict_rounds_coordinates_to_tenths_angle_to_hundredths_votes_to_integers():
    line = lines_module.Line(1.26, 2.34, 3.45001, 4.56, 12.3456, -7.891, 99.6)
    assert line.to_dict() == {
        "x1": 1.3,
        "y1": 2.3,
        "x2": 3.5,
        "y2": 4.6,
        "angle_deg": 12.35,
        "offset_px": -7.9,
        "votes": 100,
    }


def test_a_one_pixel_bool_line_survives_the_working_copy():
    """A bool mask is averaged as floats: a 1 px line gives 0.5 at half size, which must still
    count as caveline (it is a binary mask, not a probability of 0.5)."""
    mask = np.zeros((540, 960), bool)
    mask[:, 401] = True
    line = detect_lines(mask).dominant
    assert line is not None and line.offset_px == pytest.approx(-79.0, abs=0.6)
