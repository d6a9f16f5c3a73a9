"""A cave passage with a caveline in it, reproducible from (seed, length).

1. Centreline: a walk in steps of `STEP_M` whose curvature changes piecewise (straights and
   bends of 8 m radius or more, smoothed), with the floor rising and falling (depth changes)
   and the passage narrowing here and there (width and ceiling height along it).
2. Tie-offs every 4-9 m along the centreline (closer in bends), off-centre on the floor (on a rock a little
   above it) or now and then up a wall. The caveline runs straight between tie-offs in plan,
   as a laid line does, and sags between them, down to the floor at most.
3. Gaps: stretches of line hidden under silt or behind rock (rendered nowhere, in no mask).
4. Junctions: a second line tied onto the main line mid-stretch branches off to one side;
   the follower should keep the main line.
5. Markers (arrows, cookies) clipped to the line at some tie-offs.

World frame: x, y horizontal, z up, metres; the course starts at the origin heading +x. The
course is longer than `length_m` by `RUN_OUT_M` so the camera sees line at the finish.

    >>> course = make_course(seed=0, length_m=20.0)
    >>> course.line_length_m >= 20.0
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

STEP_M = 0.25  # centreline sampling
LINE_STEP_M = 0.05  # caveline sampling, for rendering
RUN_OUT_M = 8.0
ROPE_REST_M = 0.01  # a line lying on the floor is its radius above it
MAX_CUT_M = 0.25  # how far a straight stretch of line may cut inside a bend


@dataclass
class Marker:
    kind: str  # "arrow" or "cookie"
    position: np.ndarray  # (3,) on the line
    direction: np.ndarray  # (2,) unit, in plan: along the line (an arrow points this way)
    size_m: float
    rgb: tuple[float, float, float]


@dataclass
class Course:
    seed: int
    length_m: float
    centreline: np.ndarray  # (N, 3): x, y, floor z
    width_m: np.ndarray  # (N,) wall to wall
    ceiling_m: np.ndarray  # (N,) above the floor
    tie_offs: np.ndarray  # (K, 3): the main line's corners
    line: np.ndarray  # (M, 3) the main line, every LINE_STEP_M, with its sag
    line_hidden: np.ndarray  # (M,) bool: in a gap
    tie_s_m: np.ndarray  # (K,) arc length in plan of each tie-off along the main line
    line_s_m: np.ndarray  # (M,) arc length in plan of each point of `line`
    branches: list[np.ndarray] = field(default_factory=list)  # (B_i, 3) dense branch lines
    junction_s_m: list[float] = field(default_factory=list)  # where each branch leaves the main line
    markers: list[Marker] = field(default_factory=list)
    current_m_s: np.ndarray = field(default_factory=lambda: np.zeros(2))  # world, pushes the vehicle

    @property
    def line_length_m(self) -> float:
        return float(self.tie_s_m[-1])

    def nearest_centreline(self, xy: np.ndarray) -> int:
        """Index of the centreline sample nearest a plan point."""
        return int(np.argmin(np.sum((self.centreline[:, :2] - np.asarray(xy)[:2]) ** 2, axis=1)))

    def floor_z(self, xy: np.ndarray) -> float:
        """Floor height under a plan point (that of the nearest centreline sample)."""
        return float(self.centreline[self.nearest_centreline(xy), 2])

    def line_point(self, s_m: float) -> tuple[np.ndarray, float]:
        """Plan point and direction (rad) of the main line at arc length s_m."""
        s_m = float(np.clip(s_m, 0.0, self.tie_s_m[-1]))
        k = int(np.clip(np.searchsorted(self.tie_s_m, s_m, side="right") - 1, 0, len(self.tie_s_m) - 2))
        a, b = self.tie_offs[k, :2], self.tie_offs[k + 1, :2]
        t = (s_m - self.tie_s_m[k]) / max(self.tie_s_m[k + 1] - self.tie_s_m[k], 1e-9)
        return a + t * (b - a), math.atan2(b[1] - a[1], b[0] - a[0])

    def locate(self, xy: np.ndarray, near_s_m: float, window_m: float = 6.0) -> tuple[float, float, float]:
        """(arc length s, signed cross-track, line direction rad) of the main line's point
        nearest `xy`, searched within window_m of near_s_m so the progress cannot jump across a
        bend. Cross-track is signed as the controller sees it: positive when the line lies to
        the left of xy (looking along the line)."""
        a, b = self.tie_offs[:-1, :2], self.tie_offs[1:, :2]
        lo, hi = self.tie_s_m[:-1], self.tie_s_m[1:]
        near = (hi >= near_s_m - window_m) & (lo <= near_s_m + window_m)
        a, b, lo, hi = a[near], b[near], lo[near], hi[near]
        d = b - a
        length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        t = np.clip(((xy[0] - a[:, 0]) * d[:, 0] + (xy[1] - a[:, 1]) * d[:, 1]) / length**2, 0.0, 1.0)
        foot = a + t[:, None] * d
        dist = np.hypot(xy[0] - foot[:, 0], xy[1] - foot[:, 1])
        i = int(np.argmin(dist))
        ux, uy = d[i] / length[i]
        # (-uy, ux) is the line's left normal: a point on its left has the line on its right
        cross = -((xy[0] - foot[i, 0]) * -uy + (xy[1] - foot[i, 1]) * ux)
        return float(lo[i] + t[i] * length[i]), float(cross), math.atan2(uy, ux)


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    kernel = np.hanning(window + 2)[1:-1]
    kernel /= kernel.sum()
    padded = np.pad(values, window, mode="edge")
    return np.convolve(padded, kernel, mode="same")[window:-window]


def _pieces(rng, n: int, step_m: float, piece_m: tuple[float, float], draw) -> np.ndarray:
    """A piecewise-constant sequence of n samples, pieces piece_m long, each valued draw()."""
    out = np.empty(n)
    i = 0
    while i < n:
        count = max(1, int(rng.uniform(*piece_m) / step_m))
        out[i : i + count] = draw()
        i += count
    return out


def _centreline(rng, total_m: float):
    n = int(total_m / STEP_M) + 1
    curvature = _pieces(
        rng, n, STEP_M, (5.0, 15.0), lambda: 0.0 if rng.random() < 0.4 else rng.uniform(-1.0, 1.0) / 8.0
    )
    curvature[: int(4.0 / STEP_M)] = 0.0  # a straight start
    curvature = _smooth(curvature, int(4.0 / STEP_M))
    heading = np.concatenate([[0.0], np.cumsum(curvature[:-1] * STEP_M)])
    xy = np.concatenate(
        [[[0.0, 0.0]], np.cumsum(STEP_M * np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], 1), axis=0)]
    )
    slope = _smooth(
        _pieces(rng, n, STEP_M, (6.0, 20.0), lambda: 0.0 if rng.random() < 0.5 else rng.uniform(-0.15, 0.15)),
        int(6.0 / STEP_M),
    )
    floor_z = np.concatenate([[0.0], np.cumsum(slope[:-1] * STEP_M)])
    width = _smooth(
        _pieces(
            rng, n, STEP_M, (4.0, 12.0), lambda: rng.uniform(1.6, 2.4) if rng.random() < 0.25 else rng.uniform(2.8, 4.5)
        ),
        int(3.0 / STEP_M),
    )
    ceiling = _smooth(_pieces(rng, n, STEP_M, (4.0, 12.0), lambda: rng.uniform(1.6, 3.0)), int(3.0 / STEP_M))
    return np.column_stack([xy, floor_z]), width, ceiling, curvature


def _sagging(a: np.ndarray, b: np.ndarray, floor_a: float, floor_b: float, sag_m: float) -> np.ndarray:
    """Dense points of a line tied at a and b, straight in plan, sagging by sag_m in the middle
    but never below the floor (interpolated between the floor heights under the ends)."""
    count = max(2, math.ceil(np.linalg.norm(b[:2] - a[:2]) / LINE_STEP_M) + 1)
    t = np.linspace(0.0, 1.0, count)[:, None]
    points = a + t * (b - a)
    points[:, 2] -= sag_m * 4 * t[:, 0] * (1 - t[:, 0])
    floor = floor_a + t[:, 0] * (floor_b - floor_a) + ROPE_REST_M
    points[:, 2] = np.maximum(points[:, 2], floor)
    return points


MARKER_RGB = ((0.12, 0.12, 0.12), (0.95, 0.45, 0.08), (0.95, 0.95, 0.92), (0.85, 0.12, 0.10))


def make_course(seed: int, length_m: float) -> Course:
    """The course of one (seed, length): same arguments, same course."""
    rng = np.random.default_rng([seed, round(length_m * 100)])
    total_m = length_m + RUN_OUT_M + 2.0
    centreline, width, ceiling, curvature = _centreline(rng, total_m)
    n = len(centreline)
    tangent = np.gradient(centreline[:, :2], axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], 1)

    # 2. tie-offs; the first on the centreline so every course starts on the line
    ties, tie_index = [], []
    s, lateral, span = 0.0, 0.0, 0.0
    while True:
        i = min(round(s / STEP_M), n - 1)
        half = width[i] / 2
        if ties and rng.random() < 0.1 and span > 5.0:  # up a wall, after a long stretch
            lateral = float(
                np.clip(
                    (1.0 if rng.random() < 0.5 else -1.0) * (half - 0.5), lateral - 0.1 * span, lateral + 0.1 * span
                )
            )
            height = rng.uniform(0.2, 0.5)
        else:  # on the floor; the line swings across the passage by 1 m in 10 at most
            lateral = float(np.clip(lateral + rng.normal(0, 0.05) * span, -0.3 * half, 0.3 * half)) if ties else 0.0
            height = rng.uniform(0.0, 0.2)
        point = np.append(centreline[i, :2] + lateral * left[i], centreline[i, 2] + height + ROPE_REST_M)
        ties.append(point)
        tie_index.append(i)
        if i == n - 1:
            break
        # in a bend the straight line between tie-offs cuts the corner by span^2 / (8 radius):
        # keep that under MAX_CUT_M so the line stays inside the passage
        bend = float(np.abs(curvature[i : i + int(9.0 / STEP_M)]).max(initial=0.0))
        longest = math.sqrt(8 * MAX_CUT_M / bend) if bend > 0 else math.inf
        span = min(rng.uniform(4.0, 9.0), max(2.0, longest))
        if s + span > (n - 1) * STEP_M - 2.0:
            span = (n - 1) * STEP_M - s
        s += span
    ties = np.array(ties)
    tie_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ties[:, :2], axis=0), axis=1))])

    pieces = []
    for k in range(len(ties) - 1):
        span = tie_s[k + 1] - tie_s[k]
        piece = _sagging(
            ties[k],
            ties[k + 1],
            centreline[tie_index[k], 2],
            centreline[tie_index[k + 1], 2],
            rng.uniform(0.01, 0.04) * span,
        )
        pieces.append(piece if k == 0 else piece[1:])
    line = np.concatenate(pieces)
    line_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1))])

    # 3. gaps, one per 40 m or so, none in the first 5 m
    hidden = np.zeros(len(line), bool)
    for _ in range(int(rng.poisson(length_m / 40.0))):
        start = rng.uniform(5.0, max(5.0, length_m - 2.0))
        hidden |= (line_s >= start) & (line_s <= start + rng.uniform(0.4, 1.5))

    course = Course(seed, float(length_m), centreline, width, ceiling, ties, line, hidden, tie_s, line_s)

    # 4. junctions, one per 50 m or so, on stretches past the first 5 m. A branch is tied onto the
    # main line mid-stretch, where the main line runs straight on: tied at a tie-off in a bend,
    # where the main line itself turns, the two can leave as mirror images of each other about
    # the incoming line, which nothing in the view tells apart (BENCHMARKS.md, the oracle's
    # junction forks). Where along the stretch comes from a stream of its own, so the other draws
    # (markers, current) are those of a course whose branches left from the tie-offs.
    along = np.random.default_rng([seed, round(length_m * 100), 4])
    candidates = [k for k in range(1, len(ties) - 2) if 5.0 < tie_s[k] < length_m - 3.0]
    for k in rng.permutation(candidates)[: int(rng.poisson(length_m / 50.0))] if candidates else []:
        s_j = tie_s[k] + along.uniform(0.35, 0.65) * (tie_s[k + 1] - tie_s[k])
        j = int(np.argmin(np.abs(line_s - s_j)))
        start, i = line[j], course.nearest_centreline(line[j, :2])
        _, direction = course.line_point(s_j)
        side = 1.0 if rng.random() < 0.5 else -1.0
        angle = direction + side * math.radians(rng.uniform(35.0, 70.0))
        end_xy = start[:2] + rng.uniform(6.0, 12.0) * np.array([math.cos(angle), math.sin(angle)])
        end = np.append(end_xy, centreline[min(i + 8, n - 1), 2] + ROPE_REST_M)
        course.branches.append(_sagging(start, end, centreline[i, 2], end[2] - ROPE_REST_M, 0.05))
        course.junction_s_m.append(float(line_s[j]))

    # 5. markers at about one tie-off in four
    for k in range(1, len(ties) - 1):
        if rng.random() < 0.25:
            s_m = tie_s[k] + rng.uniform(-1.0, 1.0)
            xy, direction = course.line_point(s_m)
            j = int(np.argmin(np.abs(line_s - s_m)))
            kind = "arrow" if rng.random() < 0.6 else "cookie"
            heading = direction + (math.pi if rng.random() < 0.5 else 0.0)
            course.markers.append(
                Marker(
                    kind,
                    np.append(xy, line[j, 2] + 0.003),
                    np.array([math.cos(heading), math.sin(heading)]),
                    rng.uniform(0.08, 0.14),
                    MARKER_RGB[int(rng.integers(len(MARKER_RGB)))],
                )
            )

    # a current across the passage's mean direction, different for every seed
    travel = centreline[-1, :2] - centreline[0, :2]
    mean_direction = math.atan2(travel[1], travel[0])
    across = mean_direction + math.pi / 2 * (1 if rng.random() < 0.5 else -1)
    course.current_m_s = rng.uniform(0.02, 0.12) * np.array([math.cos(across), math.sin(across)])
    return course
