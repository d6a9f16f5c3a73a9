"""Post-processing: masks drawn from known lines, with the distractors real models produce."""

import json
import math

import cv2
import numpy as np
import pytest

from clvit.lines import (
    LineParams,
    acute_angle_deg,
    detect_lines,
    line_angle_deg,
    line_offset_px,
    merge_segments,
    segment_distance_px,
)

W, H = 960, 540


def line_endpoints(angle_deg, offset_px, width=W, height=H, half_length_px=2000.0):
    """Two far points of the line with this angle and centre offset (the docstring's
    convention: offset = n . (c - p), n = (-sin a, cos a))."""
    a = math.radians(angle_deg)
    d = np.array([math.cos(a), math.sin(a)])
    n = np.array([-math.sin(a), math.cos(a)])
    p = np.array([width / 2, height / 2]) - offset_px * n
    return p - half_length_px * d, p + half_length_px * d


def draw_line(mask, angle_deg, offset_px, thickness_px=4, value=1, span=(-2000.0, 2000.0)):
    h, w = mask.shape[:2]
    a = math.radians(angle_deg)
    d = np.array([math.cos(a), math.sin(a)])
    p0, _ = line_endpoints(angle_deg, offset_px, w, h, 0.0)
    start, end = p0 + span[0] * d, p0 + span[1] * d
    fixed = lambda q: (int(round(q[0] * 16)), int(round(q[1] * 16)))  # 4-bit subpixel
    cv2.line(mask, fixed(start), fixed(end), value, thickness_px, cv2.LINE_8, shift=4)
    return mask


def assert_line(line, angle_deg, offset_px, angle_tol_deg=1.0, offset_tol_px=3.0):
    assert line is not None, "expected a dominant line"
    assert acute_angle_deg(line.angle_deg, angle_deg) < angle_tol_deg, line
    # near 0/180 the direction flips and with it the offset's sign
    flipped = abs(line.angle_deg - angle_deg) > 90
    expected = -offset_px if flipped else offset_px
    assert abs(line.offset_px - expected) < offset_tol_px, line


# --- conventions, hand-computed -------------------------------------------------------


def test_angle_and_offset_conventions_hand_computed():
    assert line_angle_deg(0, 200, 960, 200) == 0.0
    assert line_angle_deg(960, 200, 0, 200) == 0.0  # undirected: [0, 180)
    assert line_angle_deg(400, 0, 400, 540) == 90.0
    assert line_angle_deg(0, 0, 540, 540) == pytest.approx(45.0)
    assert line_offset_px(0, 200, 0.0, W, H) == pytest.approx(70.0)
    assert line_offset_px(400, 0, 90.0, W, H) == pytest.approx(-80.0)
    assert line_offset_px(0, 0, 45.0, W, H) == pytest.approx(-148.492, abs=1e-3)


def test_detected_line_follows_the_documented_conventions():
    mask = np.zeros((H, W), np.uint8)
    cv2.line(mask, (0, 200), (959, 200), 1, 3)
    line = detect_lines(mask).dominant
    assert line.angle_deg == pytest.approx(0.0, abs=0.2)
    assert line.offset_px == pytest.approx(70.0, abs=1.0)
    assert line.x1 < line.x2  # (x1, y1) -> (x2, y2) runs along +x for a horizontal line

    mask[:] = 0
    cv2.line(mask, (400, 0), (400, 539), 1, 5)
    line = detect_lines(mask).dominant
    assert line.angle_deg == pytest.approx(90.0, abs=0.2)
    assert line.offset_px == pytest.approx(-80.0, abs=1.0)
    assert line.y1 < line.y2  # and down the image for a vertical one
    assert line.y1 < 5 and line.y2 > 534  # spans the drawn extent


def test_geometry_helpers():
    a = np.array([[0, 0, 10, 0]])
    b = np.array([[13, 4, 20, 4], [5, -5, 5, 5], [0, 3, 10, 3]])
    np.testing.assert_allclose(segment_distance_px(a, b)[0], [5.0, 0.0, 3.0])
    assert acute_angle_deg(179.0, 1.0) == pytest.approx(2.0)
    assert acute_angle_deg(10.0, 100.0) == pytest.approx(90.0)


def test_merging_joins_collinear_pieces_but_not_a_parallel_copy():
    params = LineParams()
    pieces = np.array([[0, 100, 200, 100], [240, 101, 500, 101], [0, 140, 400, 140]], float)
    merged = merge_segments(pieces, params)
    assert len(merged) == 2
    longest = max(merged, key=lambda s: math.hypot(s[2] - s[0], s[3] - s[1]))
    assert min(longest[0], longest[2]) == pytest.approx(0, abs=1)
    assert max(longest[0], longest[2]) == pytest.approx(500, abs=1)


# --- known lines with distractors -----------------------------------------------------

ANGLES_OFFSETS = [(90.0, 0.0), (75.0, -60.0), (110.0, 120.0), (30.0, 40.0), (150.0, -90.0), (2.0, 100.0)]


@pytest.mark.parametrize("angle_deg,offset_px", ANGLES_OFFSETS)
def test_clean_line(angle_deg, offset_px):
    mask = draw_line(np.zeros((H, W), np.uint8), angle_deg, offset_px)
    result = detect_lines(mask)
    assert_line(result.dominant, angle_deg, offset_px)
    assert len(result.lines) == 1


@pytest.mark.parametrize("angle_deg,offset_px", ANGLES_OFFSETS)
def test_noisy_line_with_gaps_blobs_spurs_and_markers(angle_deg, offset_px):
    rng = np.random.default_rng(int(angle_deg))
    mask = np.zeros((H, W), np.uint8)
    # the line in pieces with gaps of 20..50 px
    t = -700.0
    while t < 700:
        length = rng.uniform(60, 160)
        draw_line(mask, angle_deg, offset_px, thickness_px=int(rng.integers(3, 7)), span=(t, t + length))
        t += length + rng.uniform(20, 50)
    a = math.radians(angle_deg)
    d = np.array([math.cos(a), math.sin(a)])
    p0, _ = line_endpoints(angle_deg, offset_px, half_length_px=0)
    for _ in range(3):  # markers (cookies, arrows) sitting on the line
        q = p0 + rng.uniform(-250, 250) * d
        cv2.circle(mask, (int(q[0]), int(q[1])), int(rng.integers(10, 16)), 1, -1)
    for _ in range(4):  # spurs: short strokes off the line
        q = p0 + rng.uniform(-250, 250) * d
        spur_angle = math.radians(angle_deg + rng.uniform(40, 140))
        tip = q + rng.uniform(15, 30) * np.array([math.cos(spur_angle), math.sin(spur_angle)])
        cv2.line(mask, (int(q[0]), int(q[1])), (int(tip[0]), int(tip[1])), 1, 3)
    for _ in range(4):  # blobs elsewhere (reflections, splotches)
        centre = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        cv2.ellipse(
            mask,
            centre,
            (int(rng.integers(20, 45)), int(rng.integers(15, 35))),
            float(rng.uniform(0, 180)),
            0,
            360,
            1,
            -1,
        )
    mask |= (rng.random((H, W)) < 0.003).astype(np.uint8)  # salt noise
    result = detect_lines(mask)
    assert_line(result.dominant, angle_deg, offset_px)
    assert len(result.lines) == 1  # no line made of spurs, blob rims or noise


def test_fainter_parallel_shadow_in_a_probability_map_loses():
    for shadow_p in (0.3, 0.6, 0.8):  # under and over the 0.5 threshold
        prob = np.zeros((H, W), np.float32)
        draw_line(prob, 80.0, -30.0, thickness_px=5, value=0.95)
        draw_line(prob, 80.0, -30.0 + 22.0, thickness_px=5, value=shadow_p)  # the shadow
        result = detect_lines(prob)
        assert_line(result.dominant, 80.0, -30.0, offset_tol_px=2.0)
        assert all(abs(line.offset_px - (-8.0)) > 5 for line in result.lines)


def test_t_join_keeps_both_lines_dominant_first():
    mask = draw_line(np.zeros((H, W), np.uint8), 95.0, 20.0, thickness_px=5)
    # a side passage: a second line from the main line to the image's right edge
    a = math.radians(20.0)
    d = np.array([math.cos(a), math.sin(a)])
    p0, _ = line_endpoints(95.0, 20.0, half_length_px=0)
    end = p0 + 600 * d
    cv2.line(mask, (int(p0[0]), int(p0[1])), (int(end[0]), int(end[1])), 1, 3)
    result = detect_lines(mask)
    assert_line(result.dominant, 95.0, 20.0)
    assert len(result.lines) == 2
    assert acute_angle_deg(result.lines[1].angle_deg, 20.0) < 1.0
    assert result.lines[1].votes < result.dominant.votes


def test_thick_line():
    mask = draw_line(np.zeros((H, W), np.uint8), 100.0, 50.0, thickness_px=11)
    result = detect_lines(mask)
    assert_line(result.dominant, 100.0, 50.0)
    assert len(result.lines) == 1


@pytest.mark.parametrize("size", [(160, 96), (480, 270), (1920, 1080)])
def test_thresholds_scale_with_image_size(size):
    w, h = size
    scale = math.hypot(w, h) / math.hypot(W, H)
    mask = draw_line(np.zeros((h, w), np.uint8), 70.0, -50.0 * scale, thickness_px=max(1, round(4 * scale)))
    result = detect_lines(mask)
    assert (result.width, result.height) == size
    assert_line(result.dominant, 70.0, -50.0 * scale, offset_tol_px=max(1.5, 3 * scale))


def test_empty_and_noise_only_masks_give_no_line():
    empty = detect_lines(np.zeros((H, W), np.uint8))
    assert empty.dominant is None and empty.lines == []
    rng = np.random.default_rng(0)
    noise = (rng.random((H, W)) < 0.002).astype(np.uint8)
    assert detect_lines(noise).dominant is None
    low_prob = np.full((H, W), 0.2, np.float32)  # nothing above the threshold
    assert detect_lines(low_prob).dominant is None


def test_accepts_255_masks_colour_masks_and_bool():
    mask = draw_line(np.zeros((H, W), np.uint8), 60.0, 10.0, value=255)
    for variant in (mask, mask > 0, np.dstack([mask] * 3)):
        assert_line(detect_lines(variant).dominant, 60.0, 10.0)


def test_json_shape():
    mask = draw_line(np.zeros((H, W), np.uint8), 90.0, 0.0)
    out = detect_lines(mask).to_dict(source="m.png")
    text = json.dumps(out)  # plain JSON types only
    back = json.loads(text)
    assert list(back) == ["source", "width", "height", "dominant", "lines"]
    assert set(back["dominant"]) == {"x1", "y1", "x2", "y2", "angle_deg", "offset_px", "votes"}
    assert back["lines"][0] == back["dominant"]
    assert detect_lines(np.zeros((H, W), np.uint8)).to_dict("e.png")["dominant"] is None


# --- navigation signal ----------------------------------------------------------------

from clvit.lines import Line  # noqa: E402
from clvit.navigation import NavigationFilter, NavigationParams, heading_error_deg  # noqa: E402


def vertical_ish(angle_deg, offset_px):
    return Line(0, 0, 0, 0, angle_deg, offset_px, 1000)


def test_heading_error_hand_computed():
    assert heading_error_deg(vertical_ish(90.0, 0)) == 0.0
    assert heading_error_deg(vertical_ish(60.0, 0)) == -30.0  # goes up to the left
    assert heading_error_deg(vertical_ish(120.0, 0)) == 30.0
    assert heading_error_deg(vertical_ish(0.0, 0)) == -90.0


def test_lateral_offset_sign_from_a_detected_line():
    mask = np.zeros((H, W), np.uint8)
    cv2.line(mask, (600, 0), (600, 539), 1, 4)  # line right of the centre
    state = NavigationFilter().update(detect_lines(mask).dominant, W, H)
    assert state.lateral_offset_px == pytest.approx(120.0, abs=1.0)
    assert state.heading_error_deg == pytest.approx(0.0, abs=0.5)


def test_smoothing_rejects_one_bad_frame_and_follows_a_real_change():
    nav = NavigationFilter(NavigationParams(smoothing=0.5, confirm_frames=3))
    assert nav.update(vertical_ish(90.0, 10.0), W, H).heading_error_deg == 0.0
    s = nav.update(vertical_ish(100.0, 20.0), W, H)  # a small move is averaged
    assert s.heading_error_deg == pytest.approx(5.0) and s.lateral_offset_px == pytest.approx(15.0)
    s = nav.update(vertical_ish(150.0, 15.0), W, H)  # one wild frame: ignored
    assert s.outlier and s.heading_error_deg == pytest.approx(5.0)
    s = nav.update(vertical_ish(100.0, 15.0), W, H)
    assert s.heading_error_deg == pytest.approx(7.5) and not s.outlier
    for _ in range(2):  # a jump that persists ...
        assert nav.update(vertical_ish(40.0, -200.0), W, H).outlier
    s = nav.update(vertical_ish(40.0, -200.0), W, H)  # ... is taken after confirm_frames
    assert s.heading_error_deg == pytest.approx(-50.0) and s.lateral_offset_px == pytest.approx(-200.0)


def test_heading_wraps_for_near_horizontal_lines():
    nav = NavigationFilter(NavigationParams(smoothing=0.5))
    nav.update(vertical_ish(2.0, 30.0), W, H)  # heading -88
    s = nav.update(vertical_ish(178.0, -30.0), W, H)  # the same line, opposite direction
    assert not s.outlier
    # (178, -30) is (-92, +30) reversed: halfway between -88 and -92 is -90, offset +30
    assert s.heading_error_deg == pytest.approx(-90.0) and s.lateral_offset_px == pytest.approx(30.0)


def test_line_lost_after_missing_frames_and_recovery():
    nav = NavigationFilter(NavigationParams(lost_after_frames=3))
    assert nav.update(None, W, H).line_lost  # nothing seen yet
    nav.update(vertical_ish(95.0, 5.0), W, H)
    for _ in range(2):  # short dropouts hold the last value
        s = nav.update(None, W, H)
        assert not s.line_lost and s.heading_error_deg == pytest.approx(5.0)
    s = nav.update(None, W, H)
    assert s.line_lost and s.heading_error_deg is None and s.to_dict()["lateral_offset_px"] is None
    s = nav.update(vertical_ish(70.0, -40.0), W, H)  # seen again: restarts, no stale average
    assert not s.line_lost and s.heading_error_deg == pytest.approx(-20.0)
    assert s.to_dict() == {"heading_error_deg": -20.0, "lateral_offset_px": -40.0, "line_lost": False}
