"""The navigation filter against closed forms and hand computations.

- an exponential average with weight a of a constant target T reached from S has, after k
  frames, the value T - (T - S) (1 - a)^k: the smoothing weight a and 1 - a are told apart
  by any a != 0.5 (non-dyadic weights so no value is exact in binary by luck);
- the average of values in [lo, hi] stays in [lo, hi], and the stationary spread of the
  average of independent jitter of variance s^2 is s^2 a / (2 - a);
- the outlier gate of the offset is max_offset_jump_px times diagonal / 1101.45 (the
  diagonal of 960x540): 120 px at 960x540, 240 at 1920x1080, 87.16 at 640x480;
- a line's (heading, offset) and (heading -+ 180, -offset) are the same line reversed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clvit.lines import Line, line_angle_deg, line_offset_px
from clvit.navigation import (
    NavigationFilter,
    NavigationParams,
    NavigationState,
    heading_error_deg,
)

W, H = 960, 540


def measured(heading_deg: float, offset_px: float) -> Line:
    """A Line whose heading error is heading_deg (angle = heading + 90) and offset is offset_px;
    endpoints do not matter to the filter."""
    return Line(0.0, 0.0, 0.0, 0.0, heading_deg + 90.0, offset_px, 500.0)


def state(s: NavigationState) -> tuple:
    return s.heading_error_deg, s.lateral_offset_px, s.line_lost, s.outlier


@pytest.mark.parametrize("smoothing", [0.1, 0.3, 0.65, 0.85])
def test_exponential_average_closed_form(smoothing):
    """From (0, 0) towards a constant (10 deg, 50 px), both under the gates: after k frames the
    state is (10, 50) * (1 - (1 - a)^k)."""
    nav = NavigationFilter(NavigationParams(smoothing=smoothing))
    assert state(nav.update(measured(0.0, 0.0), W, H)) == (0.0, 0.0, False, False)
    for k in range(1, 40):
        s = nav.update(measured(10.0, 50.0), W, H)
        remaining = (1 - smoothing) ** k
        assert s.heading_error_deg == pytest.approx(10.0 * (1 - remaining), abs=1e-9), k
        assert s.lateral_offset_px == pytest.approx(50.0 * (1 - remaining), abs=1e-9), k
        assert s.line_lost is False and s.outlier is False


def test_first_smoothed_frame_hand_computed():
    """a = 0.3: from (0, 0), a measurement (10, 50) gives 0.3 * (10, 50) = (3, 15), not 0.7 *."""
    nav = NavigationFilter(NavigationParams(smoothing=0.3))
    nav.update(measured(0.0, 0.0), W, H)
    s = nav.update(measured(10.0, 50.0), W, H)
    assert (s.heading_error_deg, s.lateral_offset_px) == (pytest.approx(3.0), pytest.approx(15.0))
    s = nav.update(measured(10.0, 50.0), W, H)  # 3 + 0.3 * 7, 15 + 0.3 * 35
    assert (s.heading_error_deg, s.lateral_offset_px) == (pytest.approx(5.1), pytest.approx(25.5))


@pytest.mark.parametrize("smoothing", [0.15, 0.35, 0.7])
def test_long_jittered_sequence_stays_in_range_and_has_the_stationary_spread(smoothing):
    """3000 frames of (5 deg, -40 px) plus uniform jitter of +-6 deg / +-30 px: the state never
    leaves the jitter's range, and after a burn-in its standard deviation is the jitter's times
    sqrt(a / (2 - a)) (within 15 %)."""
    rng = np.random.default_rng(7)
    nav = NavigationFilter(NavigationParams(smoothing=smoothing))
    headings, offsets = [], []
    for k in range(3000):
        h = 5.0 + rng.uniform(-6, 6)
        o = -40.0 + rng.uniform(-30, 30)
        s = nav.update(measured(h, o), W, H)
        assert not s.outlier and not s.line_lost
        assert -1.0 - 1e-9 <= s.heading_error_deg <= 11.0 + 1e-9
        assert -70.0 - 1e-9 <= s.lateral_offset_px <= -10.0 + 1e-9
        if k >= 100:
            headings.append(s.heading_error_deg)
            offsets.append(s.lateral_offset_px)
    factor = math.sqrt(smoothing / (2 - smoothing))
    assert np.std(headings) == pytest.approx(12 / math.sqrt(12) * factor, rel=0.15)
    assert np.std(offsets) == pytest.approx(60 / math.sqrt(12) * factor, rel=0.15)
    assert np.mean(headings) == pytest.approx(5.0, abs=0.5) and np.mean(offsets) == pytest.approx(-40.0, abs=2.5)


@pytest.mark.parametrize(
    "width,height,inside_px,outside_px",
    [
        (960, 540, 120.0, 121.0),  # scale 1: the gate is 120 px, a jump of exactly 120 passes
        (1920, 1080, 239.0, 241.0),  # scale 2: 240 px
        (640, 480, 87.0, 87.5),  # diagonal 800: 120 * 800 / 1101.45 = 87.16 px
        (480, 270, 59.0, 61.0),  # scale 0.5: 60 px
    ],
)
def test_offset_gate_scales_with_the_image_diagonal(width, height, inside_px, outside_px):
    for jump_px, rejected in ((inside_px, False), (-inside_px, False), (outside_px, True), (-outside_px, True)):
        nav = NavigationFilter(NavigationParams(smoothing=0.3))
        nav.update(measured(0.0, 10.0), width, height)
        s = nav.update(measured(0.0, 10.0 + jump_px), width, height)
        assert s.outlier is rejected, (width, height, jump_px)
        want = 10.0 if rejected else 10.0 + 0.3 * jump_px
        assert s.lateral_offset_px == pytest.approx(want) and s.heading_error_deg == 0.0


def test_heading_gate_is_strict_at_its_value():
    for jump_deg, rejected in ((20.0, False), (-20.0, False), (20.5, True), (-20.5, True)):
        nav = NavigationFilter(NavigationParams(smoothing=0.3))
        nav.update(measured(0.0, 0.0), W, H)
        s = nav.update(measured(jump_deg, 0.0), W, H)
        assert s.outlier is rejected, jump_deg
        assert s.heading_error_deg == pytest.approx(0.0 if rejected else 0.3 * jump_deg)


def test_either_jump_alone_is_an_outlier():
    nav = NavigationFilter()
    nav.update(measured(0.0, 0.0), W, H)
    assert nav.update(measured(25.0, 0.0), W, H).outlier  # heading only
    nav = NavigationFilter()
    nav.update(measured(0.0, 0.0), W, H)
    assert nav.update(measured(0.0, 130.0), W, H).outlier  # offset only


def test_outliers_are_held_then_confirmed_after_confirm_frames_in_a_row():
    """confirm_frames = 3: the first two far frames are rejected (state held, flagged), the
    third restarts the filter at the measurement itself; the counter starts again from 0."""
    nav = NavigationFilter(NavigationParams(smoothing=0.3, confirm_frames=3))
    nav.update(measured(0.0, 0.0), W, H)
    far = measured(-50.0, -200.0)
    assert state(nav.update(far, W, H)) == (0.0, 0.0, False, True)
    assert state(nav.update(far, W, H)) == (0.0, 0.0, False, True)
    assert state(nav.update(far, W, H)) == (-50.0, -200.0, False, False)
    s = nav.update(measured(-40.0, -200.0), W, H)  # smoothing goes on from the new line
    assert state(s) == (pytest.approx(-47.0), pytest.approx(-200.0), False, False)
    back = measured(0.0, 0.0)  # a jump back needs three frames in a row again
    assert nav.update(back, W, H).outlier and nav.update(back, W, H).outlier
    assert state(nav.update(back, W, H)) == (0.0, 0.0, False, False)


def test_a_restart_starts_the_outlier_count_again():
    """Right after a confirmed restart, jumping back needs confirm_frames frames again."""
    nav = NavigationFilter(NavigationParams(smoothing=0.3, confirm_frames=3))
    nav.update(measured(0.0, 0.0), W, H)
    for target in ((60.0, 0.0), (0.0, 0.0), (60.0, 0.0)):
        far = measured(*target)
        assert nav.update(far, W, H).outlier and nav.update(far, W, H).outlier
        assert state(nav.update(far, W, H)) == (*target, False, False)


def test_an_accepted_frame_between_outliers_resets_the_count():
    nav = NavigationFilter(NavigationParams(smoothing=0.3, confirm_frames=3))
    nav.update(measured(0.0, 0.0), W, H)
    for _ in range(10):  # far, far, near, far, far, near, ...: never confirmed
        assert nav.update(measured(60.0, 0.0), W, H).outlier
        assert nav.update(measured(60.0, 0.0), W, H).outlier
        s = nav.update(measured(0.0, 0.0), W, H)
        assert not s.outlier and s.heading_error_deg == pytest.approx(0.0)


def test_a_fresh_or_restarted_filter_needs_all_confirm_frames():
    for restart in (False, True):
        nav = NavigationFilter(NavigationParams(confirm_frames=2, lost_after_frames=1))
        if restart:
            nav.update(measured(30.0, 30.0), W, H)
            assert nav.update(None, W, H).line_lost
        nav.update(measured(0.0, 0.0), W, H)
        assert nav.update(measured(80.0, 0.0), W, H).outlier  # one of two
        assert state(nav.update(measured(80.0, 0.0), W, H)) == (80.0, 0.0, False, False)


def test_missing_frames_hold_then_lose_the_line_then_restart_fresh():
    nav = NavigationFilter(NavigationParams(smoothing=0.3, lost_after_frames=4))
    assert state(nav.update(None, W, H)) == (None, None, True, False)  # nothing seen yet
    assert state(nav.update(None, W, H)) == (None, None, True, False)
    nav.update(measured(10.0, 20.0), W, H)
    for _ in range(3):  # 1..3 missing: the last state, not lost
        assert state(nav.update(None, W, H)) == (10.0, 20.0, False, False)
    assert state(nav.update(measured(10.0, 20.0), W, H)) == (10.0, 20.0, False, False)  # seen: count resets
    for _ in range(3):
        assert state(nav.update(None, W, H)) == (10.0, 20.0, False, False)
    assert state(nav.update(None, W, H)) == (None, None, True, False)  # the 4th in a row
    assert state(nav.update(None, W, H)) == (None, None, True, False)  # and stays lost
    # seen again, far from the old state: taken as it is (no stale average, no outlier)
    assert state(nav.update(measured(-60.0, 300.0), W, H)) == (-60.0, 300.0, False, False)
    assert state(nav.update(measured(-50.0, 300.0), W, H)) == (pytest.approx(-57.0), 300.0, False, False)


def test_to_dict_adds_the_metric_fields_only_with_a_camera_model():
    s = NavigationState(1.0, 2.0, False, heading_error_rad=0.123456, cross_track_m=-0.98765, metric=True)
    assert s.to_dict() == {
        "heading_error_deg": 1.0,
        "lateral_offset_px": 2.0,
        "line_lost": False,
        "heading_error_rad": 0.1235,
        "cross_track_m": -0.988,
    }
    lost = NavigationState(None, None, True, metric=True)
    assert lost.to_dict() == {
        "heading_error_deg": None,
        "lateral_offset_px": None,
        "line_lost": True,
        "heading_error_rad": None,
        "cross_track_m": None,
    }
    assert "cross_track_m" not in NavigationState(1.0, 2.0, False, heading_error_rad=0.1, cross_track_m=0.2).to_dict()


def test_to_dict_rounds_and_keeps_none():
    s = NavigationState(12.3456, -7.891, False)
    assert s.to_dict() == {"heading_error_deg": 12.35, "lateral_offset_px": -7.9, "line_lost": False}
    assert NavigationState(None, None, True).to_dict() == {
        "heading_error_deg": None,
        "lateral_offset_px": None,
        "line_lost": True,
    }


@pytest.mark.parametrize(
    "angle_deg,want",
    [(90.0, 0.0), (0.0, -90.0), (179.5, 89.5), (180.0, -90.0), (270.0, 0.0), (-30.0, 60.0), (359.0, 89.0)],
)
def test_heading_error_is_in_range_for_any_angle(angle_deg, want):
    assert heading_error_deg(Line(0, 0, 0, 0, angle_deg, 0.0, 1.0)) == pytest.approx(want)


# --- through the wrap at +-90 deg -----------------------------------------------------


@pytest.mark.parametrize("smoothing,want", [(0.3, (88.0, 53.0)), (0.6, (-89.0, -56.0))])
def test_smoothing_across_plus_90_hand_computed(smoothing, want):
    """State (85, 50). The measurement at heading -85, offset -60 is, reversed, (95, 60): a
    jump of (+10, +10). a = 0.3: (88, 53), in range. a = 0.6: (91, 56), which is the line
    (91 - 180, -56) = (-89, -56)."""
    nav = NavigationFilter(NavigationParams(smoothing=smoothing))
    nav.update(measured(85.0, 50.0), W, H)
    s = nav.update(measured(-85.0, -60.0), W, H)
    assert not s.outlier
    assert (s.heading_error_deg, s.lateral_offset_px) == (pytest.approx(want[0]), pytest.approx(want[1]))


@pytest.mark.parametrize("smoothing,want", [(0.3, (-88.0, 53.0)), (0.6, (89.0, -56.0))])
def test_smoothing_across_minus_90_hand_computed(smoothing, want):
    """Mirror image: state (-85, 50), measurement (85, -60) = reversed (-95, 60): a jump of
    (-10, +10). a = 0.6: (-91, 56) = (89, -56)."""
    nav = NavigationFilter(NavigationParams(smoothing=smoothing))
    nav.update(measured(-85.0, 50.0), W, H)
    s = nav.update(measured(85.0, -60.0), W, H)
    assert not s.outlier
    assert (s.heading_error_deg, s.lateral_offset_px) == (pytest.approx(want[0]), pytest.approx(want[1]))


def test_the_range_is_half_open_minus_90_in_plus_90_out():
    """With a = 0.5 (exact): from -85 a jump of -10 lands on -90.0, which is in range (kept,
    offset unchanged); from 85 a jump of +10 lands on 90.0, which is -90 reversed."""
    nav = NavigationFilter(NavigationParams(smoothing=0.5))
    nav.update(measured(-85.0, 40.0), W, H)
    s = nav.update(measured(-95.0 + 180.0, -40.0), W, H)  # (-95, 40) reversed
    assert (s.heading_error_deg, s.lateral_offset_px) == (-90.0, 40.0)
    nav = NavigationFilter(NavigationParams(smoothing=0.5))
    nav.update(measured(85.0, 40.0), W, H)
    s = nav.update(measured(95.0 - 180.0, -40.0), W, H)  # (95, 40) reversed
    assert (s.heading_error_deg, s.lateral_offset_px) == (-90.0, -40.0)


def test_a_restart_after_outliers_takes_the_measurement_unflipped():
    """Confirmed jumps restart at the line as measured, even when the jump crossed the wrap."""
    nav = NavigationFilter(NavigationParams(confirm_frames=2))
    nav.update(measured(-80.0, 10.0), W, H)
    far = measured(45.0, 200.0)  # 125 deg away: the filter sees it reversed (-135, -200), still an outlier
    assert nav.update(far, W, H).outlier
    assert state(nav.update(far, W, H)) == (45.0, 200.0, False, False)


def test_a_jump_just_past_90_deg_is_the_same_line_reversed():
    """Gates open, smoothing 1: from the line at angle 45 (heading -45), the line at 135.5
    (heading 45.5) is 90.5 deg away, which the filter takes as -89.5 with the line reversed;
    the state must still be that line, (45.5, 70), not (45.5, -70)."""
    nav = NavigationFilter(NavigationParams(smoothing=1.0, max_heading_jump_deg=1000.0, max_offset_jump_px=1e9))
    nav.update(Line(0, 0, 0, 0, 45.0, 30.0, 1.0), W, H)
    s = nav.update(Line(0, 0, 0, 0, 135.5, 70.0, 1.0), W, H)
    assert (s.heading_error_deg, s.lateral_offset_px) == (pytest.approx(45.5), pytest.approx(70.0))


def test_select_takes_the_line_nearest_in_units_of_the_gates():
    """State (0 deg, 0 px). Candidates: a line 6 deg off (6 / 20 = 0.30 gate units) and one 50 px
    off (50 / 120 = 0.42 at 960x540, 50 / 240 = 0.21 at 1920x1080: the gate scales with the
    diagonal). Before anything is followed, the dominant (first) line; no lines, None."""
    turned, shifted = measured(6.0, 0.0), measured(0.0, 50.0)
    for (width, height), want in (((960, 540), turned), ((1920, 1080), shifted)):
        nav = NavigationFilter()
        assert nav.select([], width, height) is None
        assert nav.select([shifted, turned], width, height) is shifted  # nothing followed yet
        nav.update(measured(0.0, 0.0), width, height)
        assert nav.select([shifted, turned], width, height) is want, (width, height)
        assert nav.select([turned, shifted], width, height) is want
    # the diagonal, not the width: a portrait 540x960 frame has the gate of 960x540 (120 px), so
    # 50 px (0.42) is nearer than 9 deg (0.45)
    nav = NavigationFilter()
    nav.update(measured(0.0, 0.0), 540, 960)
    assert nav.select([measured(9.0, 0.0), shifted], 540, 960) is shifted
    # through the wrap: from 85 deg, the line at -87 deg is 8 deg away (the same line reversed)
    nav = NavigationFilter()
    nav.update(measured(85.0, 10.0), W, H)
    wrapped, far = measured(-87.0, -10.0), measured(70.0, 10.0)
    assert nav.select([far, wrapped], W, H) is wrapped


# --- properties -----------------------------------------------------------------------


def same_line(h1, o1, h2, o2, tol=1e-6) -> bool:
    for flip in (0.0, 180.0, -180.0):
        sign = -1.0 if flip else 1.0
        if abs(h1 + flip - h2) <= tol and abs(sign * o1 - o2) <= tol:
            return True
    return False


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    st.lists(st.tuples(st.floats(0.0, 179.99), st.floats(-300, 300)), min_size=2, max_size=30),
    st.sampled_from([(960, 540), (640, 480), (1920, 1080)]),
)
def test_unsmoothed_with_open_gates_every_state_is_the_measured_line(measurements, size):
    """smoothing 1 and gates wider than any jump: each state is the measured line itself, in
    range, whichever way the wrap decided to describe it."""
    nav = NavigationFilter(NavigationParams(smoothing=1.0, max_heading_jump_deg=1000.0, max_offset_jump_px=1e9))
    previous = None
    for angle_deg, offset_px in measurements:
        if previous is not None and abs(abs(angle_deg - previous) - 90.0) < 1e-6:
            continue  # exactly perpendicular: either description of the jump is as near (docs/mutation.md)
        s = nav.update(Line(0, 0, 0, 0, angle_deg, offset_px, 1.0), *size)
        assert -90.0 <= s.heading_error_deg < 90.0
        assert same_line(s.heading_error_deg, s.lateral_offset_px, angle_deg - 90.0, offset_px), (
            angle_deg,
            offset_px,
            s,
        )
        previous = angle_deg


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    x1=st.floats(-200, 1200),
    y1=st.floats(-200, 800),
    x2=st.floats(-200, 1200),
    y2=st.floats(-200, 800),
    smoothing=st.sampled_from([0.3, 1.0]),
)
def test_the_signal_of_a_line_does_not_depend_on_the_order_of_its_endpoints(x1, y1, x2, y2, smoothing):
    if math.hypot(x2 - x1, y2 - y1) < 1.0:
        return
    signals = []
    for a, b in (((x1, y1), (x2, y2)), ((x2, y2), (x1, y1))):
        angle = line_angle_deg(*a, *b)
        line = Line(*a, *b, angle, line_offset_px(*a, angle, W, H), 1.0)
        nav = NavigationFilter(NavigationParams(smoothing=smoothing))
        signals.append(state(nav.update(line, W, H)))
        signals.append(state(nav.update(line, W, H)))
    for one, other in ((signals[0], signals[2]), (signals[1], signals[3])):
        assert one[0] == pytest.approx(other[0], abs=1e-9) and one[1] == pytest.approx(other[1], abs=1e-6)
