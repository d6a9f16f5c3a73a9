"""The navigation signal: heading error and lateral offset from the dominant caveline, smoothed
over a stream of frames, and a flag for when the line is lost.

For a forward-looking camera following the line away from the vehicle:

- `heading_error_deg` = angle_deg - 90, in [-90, 90): 0 when the line runs straight up the
  image, positive when it leans to the right as it goes up (steer right), negative when it
  leans left. A line at angle 60 (going up to the left) gives -30; at 120 gives +30.
- `lateral_offset_px` = the line's `offset_px`: the signed perpendicular distance from the image
  centre to the line, positive when the line lies to the right of the centre (vertical line at
  x = 600 in a 960-wide image: +120; at x = 400: -80).

The robot moves smoothly, so the filter is an exponential average with an outlier gate: a
measurement that jumps more than `max_heading_jump_deg` / `max_offset_jump_px` from the
smoothed state is ignored, unless such jumps persist for `confirm_frames` frames in a row (the
line really moved, e.g. a turn at a junction), then the filter restarts from it. Frames without
a line hold the last state; after `lost_after_frames` of them in a row the line is lost and the
fields are None until the line is seen again. Given all of a frame's lines, `select` picks the
one that continues the line being followed (at a junction: not the branch), and refuses a new
line that runs across the direction of travel (see `select`).

With a camera model (`NavigationFilter(camera=...)`, see clvit.camera) the state also carries
the smoothed line on the floor in the vehicle's units: `heading_error_rad` and
`cross_track_m`, signed by REP 103 (positive: the line turns / lies to the left, so the
vehicle should yaw / move left). Without one those fields stay None and `to_dict` leaves
them out, so the pixel signal is exactly what it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import CameraModel, floor_line_from_signal
from .lines import REFERENCE_SIZE, Line, LineParams, LineResult, lines_to_steer_by


@dataclass
class NavigationParams:
    smoothing: float = 0.4  # weight of a new measurement in the exponential average (1 = none)
    max_heading_jump_deg: float = 20.0
    max_offset_jump_px: float = 120.0  # at 960x540; scaled with the image diagonal
    confirm_frames: int = 3
    lost_after_frames: int = 5
    max_new_line_lean_deg: float = 65.0  # `select` refuses a new line leaning further from the image's up axis


@dataclass
class NavigationState:
    heading_error_deg: float | None
    lateral_offset_px: float | None
    line_lost: bool
    outlier: bool = False  # this frame's line was rejected by the gate
    heading_error_rad: float | None = None  # with a camera model: the line on the floor, REP 103
    cross_track_m: float | None = None
    metric: bool = False  # a camera model was given (the two fields above are part of the signal)

    def to_dict(self) -> dict:
        out = {
            "heading_error_deg": None if self.heading_error_deg is None else round(self.heading_error_deg, 2),
            "lateral_offset_px": None if self.lateral_offset_px is None else round(self.lateral_offset_px, 1),
            "line_lost": self.line_lost,
        }
        if self.metric:
            out["heading_error_rad"] = None if self.heading_error_rad is None else round(self.heading_error_rad, 4)
            out["cross_track_m"] = None if self.cross_track_m is None else round(self.cross_track_m, 3)
        return out


def heading_error_deg(line: Line) -> float:
    """Unsmoothed heading error of one line, in [-90, 90)."""
    return (line.angle_deg - 90.0 + 90.0) % 180.0 - 90.0


def _wrap_heading_deg(value: float) -> float:
    return (value + 90.0) % 180.0 - 90.0


def _same_line_in_range(heading_deg: float, offset_px: float) -> tuple[float, float]:
    """(heading, offset) of the same line with the heading brought into [-90, 90).

    A heading past +-90 describes the line with its direction reversed, and reversing a line's
    direction flips the side its normal points to, so the offset's sign flips with it. The test
    is on the range itself: comparing a wrapped value with the unwrapped one would also fire
    on float rounding inside the range.
    """
    if heading_deg >= 90.0:
        return heading_deg - 180.0, -offset_px
    if heading_deg < -90.0:
        return heading_deg + 180.0, -offset_px
    return heading_deg, offset_px


class NavigationFilter:
    """Feed it the dominant line of each frame (or None) in order; read the smoothed signal.

    >>> nav = NavigationFilter()
    >>> nav.update(None, 960, 540).line_lost
    True
    """

    def __init__(self, params: NavigationParams | None = None, camera: CameraModel | None = None):
        self.params = params or NavigationParams()
        self.camera = camera
        self.reset()

    def reset(self) -> None:
        self._heading_deg: float | None = None
        self._offset_px: float | None = None
        self._frames_missing = 0
        self._outliers_in_a_row = 0

    def update(self, line: Line | None, width: int, height: int) -> NavigationState:
        state = self._update_px(line, width, height)
        if self.camera is None:
            return state
        state.metric = True
        if state.heading_error_deg is not None and state.lateral_offset_px is not None:
            floor = floor_line_from_signal(self.camera, state.heading_error_deg, state.lateral_offset_px, width, height)
            if floor is not None:  # a line above the horizon is no line on the floor
                state.heading_error_rad, state.cross_track_m = floor.heading_error_rad, floor.cross_track_m
        return state

    def select(self, lines: list[Line], width: int, height: int) -> Line | None:
        """The line to follow among a frame's lines (clvit.lines' survivors, dominant first).

        1. A line leaning more than `max_new_line_lean_deg` from the image's up axis runs across
           the direction of travel: a line on the floor ahead at 45 deg to the vehicle's heading
           already leans 61-69 deg in the simulator's bow camera (0.8 m up, pitched 35 deg,
           line 1.2-2 m ahead), a line across the passage lies near horizontal. Such a line is
           taken only as the continuation of the line being followed (inside the outlier gate,
           e.g. in a tight bend), never as a new line: a detector's false line along the
           frame's bottom edge would otherwise pass the gate after `confirm_frames` frames and
           turn the vehicle across the passage.
        2. Of the rest, the one nearest the line being followed, in units of the outlier gate,
           so at a junction the follower keeps its line even when the branch is the stronger;
           the dominant one when nothing is being followed yet.

        Leans (pixels): (100, 200) -> (300, 100) leans atan(200 / 100) = 63.4 deg, taken as a
        new line; (100, 200) -> (300, 110) leans atan(200 / 90) = 65.8 deg, taken only as the
        continuation; a bottom-edge line (0, 265) -> (479, 262) leans atan(479 / 3) = 89.6 deg."""
        p = self.params
        if self._heading_deg is None:
            return next((line for line in lines if abs(heading_error_deg(line)) <= p.max_new_line_lean_deg), None)
        scale = math.hypot(width, height) / math.hypot(*REFERENCE_SIZE)

        def distance(line: Line) -> float:
            heading_jump, offset_jump = self._jumps(line)
            return abs(heading_jump) / p.max_heading_jump_deg + abs(offset_jump) / (p.max_offset_jump_px * scale)

        def acceptable(line: Line) -> bool:
            return abs(heading_error_deg(line)) <= p.max_new_line_lean_deg or self._inside_gate(line, scale)

        return min(filter(acceptable, lines), key=distance, default=None)

    def _inside_gate(self, line: Line, scale: float) -> bool:
        """`line` continues the smoothed state: it would pass the outlier gate."""
        heading_jump, offset_jump = self._jumps(line)
        p = self.params
        return abs(heading_jump) <= p.max_heading_jump_deg and abs(offset_jump) <= p.max_offset_jump_px * scale

    def _jumps(self, line: Line) -> tuple[float, float]:
        """(heading, offset) change from the smoothed state to `line`, as the same line."""
        assert self._heading_deg is not None and self._offset_px is not None  # only called with a state
        heading, offset = heading_error_deg(line), line.offset_px
        # a line near horizontal can wrap from -89 to +89: that is the same line with its
        # direction flipped, and with it the sign of its offset
        raw_diff = heading - self._heading_deg
        if abs(raw_diff) > 90.0:
            offset = -offset
        return _wrap_heading_deg(raw_diff), offset - self._offset_px

    def _update_px(self, line: Line | None, width: int, height: int) -> NavigationState:
        p = self.params
        if line is None:
            self._frames_missing += 1
            if self._frames_missing >= p.lost_after_frames or self._heading_deg is None:
                self.reset()
                self._frames_missing = p.lost_after_frames
                return NavigationState(None, None, True)
            return NavigationState(self._heading_deg, self._offset_px, False)

        self._frames_missing = 0
        heading, offset = heading_error_deg(line), line.offset_px
        if self._heading_deg is None:
            self._heading_deg, self._offset_px = heading, offset
            return NavigationState(heading, offset, False)

        heading_jump, offset_jump = self._jumps(line)
        scale = math.hypot(width, height) / math.hypot(*REFERENCE_SIZE)
        if not self._inside_gate(line, scale):
            self._outliers_in_a_row += 1
            if self._outliers_in_a_row < p.confirm_frames:
                return NavigationState(self._heading_deg, self._offset_px, False, outlier=True)
            self._heading_deg, self._offset_px = heading_error_deg(line), line.offset_px
            self._outliers_in_a_row = 0
            return NavigationState(self._heading_deg, self._offset_px, False)

        self._outliers_in_a_row = 0
        assert self._heading_deg is not None and self._offset_px is not None  # set on the first line
        self._heading_deg, self._offset_px = _same_line_in_range(
            self._heading_deg + p.smoothing * heading_jump, self._offset_px + p.smoothing * offset_jump
        )
        return NavigationState(self._heading_deg, self._offset_px, False)


@dataclass
class Steering:
    """What a frame's probability map gives a vehicle to steer by."""

    mask: np.ndarray  # uint8 {0, 1}, at the map's size
    lines: LineResult  # clvit.lines.lines_to_steer_by: a flooded mask has no line
    followed: Line | None  # the line the signal follows (NavigationFilter.select)
    navigation: NavigationState


def steer(probability: np.ndarray, line_params: LineParams, navigation: NavigationFilter) -> Steering:
    """The mask, the lines to steer by, the one to follow (at a junction the continuation of the
    line being followed, not the branch) and the navigation filter updated with it: one
    definition for `clvit detect`, `clvit follow` and `clvit sim`. A binary mask (0/1) works as
    a probability map here."""
    h, w = probability.shape
    mask = (probability > line_params.probability_threshold).astype(np.uint8)
    lines = lines_to_steer_by(probability, line_params)
    followed = navigation.select(lines.lines, w, h)
    return Steering(mask, lines, followed, navigation.update(followed, w, h))
