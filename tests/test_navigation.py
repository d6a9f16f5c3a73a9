"""The navigation signal over long sequences, checked against the geometry on every frame.

Expected values are derived here from the line's geometry, independently of `clvit.lines`'
angle/offset convention: for a line crossing the image's middle row at x = x_mid and leaning
by lean_deg from the vertical (positive: it goes up to the right),

- the heading error is lean_deg;
- the lateral offset is (x_mid - cx) * cos(lean): the perpendicular distance from the centre
  to the line, positive when the line lies right of the centre.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from clvit.lines import Line, LineParams, line_angle_deg, line_offset_px
from clvit.navigation import NavigationFilter, NavigationParams, steer


def line_through(x_mid: float, lean_deg: float, width: int, height: int, reverse: bool = False) -> Line:
    """The line through (x_mid, height/2) that goes up the image leaning lean_deg to the right."""
    up = (math.sin(math.radians(lean_deg)), -math.cos(math.radians(lean_deg)))  # screen, y down
    half = 0.4 * height
    x1, y1 = x_mid - up[0] * half, height / 2 - up[1] * half  # lower end
    x2, y2 = x_mid + up[0] * half, height / 2 + up[1] * half  # upper end
    if reverse:
        x1, y1, x2, y2 = x2, y2, x1, y1
    angle = line_angle_deg(x1, y1, x2, y2)
    return Line(x1, y1, x2, y2, angle, line_offset_px(x1, y1, angle, width, height), 1000.0)


def expected_signal(x_mid: float, lean_deg: float, width: int) -> tuple[float, float]:
    return lean_deg, (x_mid - width / 2) * math.cos(math.radians(lean_deg))


def same_line(heading, offset, want_heading, want_offset, tol_deg, tol_px) -> bool:
    """(h, o) and (h -+ 180, -o) describe one line (its direction reversed)."""
    for flip in (0.0, 180.0, -180.0):
        sign = -1.0 if flip else 1.0
        if abs(heading + flip - want_heading) <= tol_deg and abs(sign * offset - want_offset) <= tol_px:
            return True
    return False


def test_reproduction_of_the_sign_flip_on_float_rounding():
    nav = NavigationFilter()
    for angle in (90.0, 90.000001, 89.999999, 90.0):
        assert nav.update(Line(600, 0, 600, 540, angle, 120.0, 100), 960, 540).lateral_offset_px == 120.0


@pytest.mark.parametrize("width,height", [(960, 540), (320, 180), (640, 480)])
@pytest.mark.parametrize("reverse", [False, True])
def test_unsmoothed_signal_matches_the_geometry_on_every_frame(width, height, reverse):
    nav = NavigationFilter(NavigationParams(smoothing=1.0))
    for k in range(400):  # slowly rotating from -70 to +70 deg while sweeping across the frame
        lean = -70.0 + 0.35 * k
        x_mid = width / 2 + 0.3 * width * math.sin(k / 40.0)
        state = nav.update(line_through(x_mid, lean, width, height, reverse), width, height)
        want_heading, want_offset = expected_signal(x_mid, lean, width)
        assert not state.outlier and not state.line_lost
        assert state.heading_error_deg == pytest.approx(want_heading, abs=1e-6)
        assert state.lateral_offset_px == pytest.approx(want_offset, abs=1e-6)
        if abs(want_offset) > 1e-6:
            assert math.copysign(1, state.lateral_offset_px) == math.copysign(1, want_offset)


@pytest.mark.parametrize("smoothing", [0.2, 0.4, 0.7])
def test_smoothed_signal_keeps_sign_and_follows_with_bounded_lag(smoothing):
    """A ramp of r per frame is followed by an exponential average with a lag of r (1 - a) / a."""
    width, height = 960, 540
    nav = NavigationFilter(NavigationParams(smoothing=smoothing))
    lean_rate, x_rate = 0.2, 1.5  # deg and px per frame
    lag_deg = lean_rate * (1 - smoothing) / smoothing + 1e-6
    lag_px = (x_rate + 0.2 * 400) * (1 - smoothing) / smoothing  # offset also moves with the lean
    for k in range(300):
        lean, x_mid = -30.0 + lean_rate * k, 300.0 + x_rate * k  # crosses the centre at k = 120
        state = nav.update(line_through(x_mid, lean, width, height, reverse=k % 2 == 1), width, height)
        want_heading, want_offset = expected_signal(x_mid, lean, width)
        assert abs(state.heading_error_deg - want_heading) <= lag_deg + 1e-6
        assert abs(state.lateral_offset_px - want_offset) <= lag_px
        if abs(want_offset) > lag_px:  # away from the crossing, the sign is the geometry's
            assert (state.lateral_offset_px > 0) == (want_offset > 0), k


def test_rotation_through_the_horizontal_wrap_keeps_one_consistent_line():
    """A line turning through horizontal (lean 90 deg) flips its heading from +90 to -90; the
    pair (heading, offset) must keep describing the same line on every frame."""
    width, height = 960, 540
    for smoothing in (1.0, 0.5):
        nav = NavigationFilter(NavigationParams(smoothing=smoothing, max_heading_jump_deg=30.0))
        for k in range(200):
            lean = 60.0 + 0.3 * k  # 60 -> 120 deg: through horizontal at k = 100
            x_mid = 400.0
            state = nav.update(line_through(x_mid, lean, width, height), width, height)
            assert -90.0 <= state.heading_error_deg < 90.0
            want_heading, want_offset = expected_signal(x_mid, lean, width)
            tol_deg = 0.3 * (1 - smoothing) / smoothing + 1e-6
            assert same_line(
                state.heading_error_deg,
                state.lateral_offset_px,
                want_heading,
                want_offset,
                tol_deg,
                3.0 + 200 * math.radians(tol_deg),
            ), (k, state)


def test_endpoint_order_does_not_change_the_signal():
    width, height = 960, 540
    for lean in (-60.0, -5.0, 0.0, 12.5, 45.0, 80.0):
        for x_mid in (100.0, 480.0, 777.0):
            a = NavigationFilter().update(line_through(x_mid, lean, width, height), width, height)
            b = NavigationFilter().update(line_through(x_mid, lean, width, height, reverse=True), width, height)
            assert a.heading_error_deg == pytest.approx(b.heading_error_deg, abs=1e-9)
            assert a.lateral_offset_px == pytest.approx(b.lateral_offset_px, abs=1e-9)


def test_select_keeps_the_followed_line_at_a_junction():
    """Following a vertical line at x = 500; the frame shows a stronger branch leaning 45 deg
    and the line itself a little to the right: the line is chosen, not the branch."""
    width, height = 960, 540
    nav = NavigationFilter()
    main = line_through(500, 0.0, width, height)
    nav.update(main, width, height)
    branch = line_through(520, 45.0, width, height)
    branch.votes = 5000.0
    ahead = line_through(510, 3.0, width, height)
    assert nav.select([branch, ahead], width, height) is ahead
    assert NavigationFilter().select([branch, ahead], width, height) is branch  # nothing followed yet
    assert nav.select([], width, height) is None


def segment(x1: float, y1: float, x2: float, y2: float, width: int, height: int) -> Line:
    angle = line_angle_deg(x1, y1, x2, y2)
    return Line(x1, y1, x2, y2, angle, line_offset_px(x1, y1, angle, width, height), 1000.0)


def test_a_bottom_edge_line_is_not_taken_for_the_line():
    """Fixed bug: following a vertical line, the line fades and the detector draws one along the
    frame's bottom edge instead; the gate used to accept it after `confirm_frames` frames (heading
    error ~ -90 deg: steer across the passage). Now it is refused: the filter holds the line it
    had, then reports the line lost."""
    width, height = 480, 270
    nav = NavigationFilter()
    followed = line_through(250, 0.0, width, height)
    for _ in range(3):
        nav.update(nav.select([followed], width, height), width, height)
    bottom = segment(0, 265, 479, 262, width, height)  # leans atan(479 / 3) = 89.6 deg
    states = [nav.update(nav.select([bottom], width, height), width, height) for _ in range(8)]
    for state in states:
        assert state.heading_error_deg is None or abs(state.heading_error_deg) < 1.0
    assert states[-1].line_lost
    assert NavigationFilter().select([bottom], width, height) is None  # nor as the first line


@pytest.mark.parametrize(
    "end,taken_as_new",
    [((300, 100), True), ((300, 110), False), ((100 - 200, 100), True), ((100 - 200, 110), False)],
)
def test_lean_bound_for_a_new_line(end, taken_as_new):
    """From (100, 200) to `end`: 200 px across and 100 px up leans atan(2) = 63.4 deg, 90 px up
    atan(200 / 90) = 65.8 deg, to either side; the bound is 65 deg."""
    width, height = 480, 270
    line = segment(100, 200, *end, width, height)
    assert (NavigationFilter().select([line], width, height) is line) == taken_as_new
    upright = line_through(240, 5.0, width, height)
    assert NavigationFilter().select([line, upright], width, height) is (line if taken_as_new else upright)


def test_a_line_turning_across_stays_followed_when_continuous():
    """A tight bend: the followed line turns 5 deg a frame from upright to 85 deg; every frame it
    is inside the gate, so it stays the line (the signal follows it past the 65 deg bound), while
    the same 85 deg line seen fresh would be refused."""
    width, height = 480, 270
    nav = NavigationFilter(NavigationParams(smoothing=1.0))
    for lean in range(0, 90, 5):
        line = line_through(240, float(lean), width, height)
        assert nav.select([line], width, height) is line
        state = nav.update(line, width, height)
        assert state.heading_error_deg == pytest.approx(lean, abs=1e-6)
    assert NavigationFilter().select([line_through(240, 85.0, width, height)], width, height) is None


@pytest.mark.parametrize("angle_deg", [25.0, 155.0])
def test_a_line_leaning_exactly_the_bound_is_taken(angle_deg):
    """Angles 25 and 155 deg lean exactly 65 deg (heading error (a - 90 + 90) % 180 - 90 = -65,
    +65), the bound itself: taken as a first line, and, while an upright line is followed, as a
    new line although it is 65 deg outside the 20 deg gate."""
    width, height = 480, 270
    at_bound = Line(0.0, 0.0, 1.0, 1.0, angle_deg, 0.0, 1000.0)
    assert NavigationFilter().select([at_bound], width, height) is at_bound
    nav = NavigationFilter()
    nav.update(line_through(240, 0.0, width, height), width, height)
    assert nav.select([at_bound], width, height) is at_bound


def test_steer_thresholds_strictly_and_by_the_line_params_given():
    """A 4 px vertical band of probability 0.5 is no caveline at threshold 0.5 (strictly above
    counts); at 0.7 it is a 4 x 90 px mask and the line to follow; with the threshold raised to
    0.8 in the LineParams given, neither the mask nor the lines see it."""
    probability = np.zeros((90, 160), np.float32)
    probability[:, 78:82] = 0.5
    at_threshold = steer(probability, LineParams(), NavigationFilter())
    assert at_threshold.mask.dtype == np.uint8 and at_threshold.mask.sum() == 0
    assert at_threshold.followed is None
    probability[:, 78:82] = 0.7
    seen = steer(probability, LineParams(), NavigationFilter())
    assert seen.mask.sum() == 4 * 90 and seen.followed is not None
    assert abs(seen.followed.offset_px - (79.5 - 80.0)) <= 1.0 and not seen.navigation.line_lost
    strict = steer(probability, LineParams(probability_threshold=0.8), NavigationFilter())
    assert strict.mask.sum() == 0 and strict.lines.lines == [] and strict.followed is None
