"""From a caveline mask to the lines a vehicle can steer by (paper Sec. III-C.5).

The pipeline, each step a plain function over arrays (OpenCV style):

1. `clean_mask`: threshold a probability map (or take a binary mask as it is) and cut out
   blobs thicker than any caveline (markers, cookies, a model's splotches), so a marker on the
   line leaves a gap rather than a fan of false segments.
2. `find_segments`: candidate segments by the probabilistic Hough transform (cv2.HoughLinesP).
3. `merge_segments`: iteratively merge segment pairs whose acute angle, shortest
   (segment-to-segment) Euclidean distance and collinearity are under thresholds; this
   closes gaps and collapses the many parallel segments Hough finds along a thick line.
4. `vote_lines`: every merged line collects support from mask pixels within a band around it
   (weighted by probability when a probability map is given); non-maxima suppression in
   Hough space (angle, perpendicular distance) keeps the strongest of near-duplicates, so a
   fainter parallel copy (the line's shadow) loses to the line. The winner is the dominant
   caveline; the other survivors are junctions and T-joins.
5. Each surviving line is refitted (weighted least squares) to its own band pixels.

An empty mask, or one whose support is under `LineParams.min_votes_px`, gives no dominant
line: `None`, never a guess. For steering, `lines_to_steer_by` also takes a mask that covers more
than `MAX_MASK_SHARE` of the frame as no line (what the simulator and `clvit follow` share).

Conventions (image coordinates, x right, y down, pixels of the input mask):

- `angle_deg` is the line's direction measured from the +x axis, in [0, 180). The line's
  direction vector is d = (cos angle, sin angle), so it points down the image (for a
  horizontal line: to the right); (x1, y1) -> (x2, y2) runs along d.
- `offset_px` is the signed perpendicular distance from the image centre c = (W/2, H/2) to
  the infinite line through p = (x1, y1): offset = n . (c - p) with n = (-sin a, cos a), the
  normal on the right-hand side of d as it looks on screen. Positive when the centre lies to
  the right of the line's direction.

Hand-computed examples for a 960x540 image (centre (480, 270)):

- horizontal line y = 200: angle 0, d = (1, 0), n = (0, 1); offset = 270 - 200 = +70
  (the centre is below the line, i.e. right of a rightward direction).
- vertical line x = 400: angle 90, d = (0, 1), n = (-1, 0); offset = -(480 - 400) = -80
  (travelling down the screen, the centre lies on the left).
- the diagonal through (0, 0) and (540, 540): angle 45, n = (-0.7071, 0.7071);
  offset = 0.7071 * ((270 - 0) - (480 - 0)) = -148.49.

Example::

    >>> import numpy as np, cv2
    >>> mask = np.zeros((540, 960), np.uint8)
    >>> _ = cv2.line(mask, (400, 0), (400, 539), 1, 5)
    >>> result = detect_lines(mask)
    >>> round(result.dominant.angle_deg), round(result.dominant.offset_px)
    (90, -80)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

REFERENCE_SIZE = (960, 540)  # the paper's input size; pixel thresholds below are given at it


_FLOOR_PX = {"vote_band_px": 2.0, "merge_collinear_px": 3.0, "max_segment_gap_px": 2.0, "nms_distance_px": 6.0}


@dataclass
class LineParams:
    """Post-processing thresholds. Pixel values are at 960x540 and scale with the image
    diagonal (`scaled_to`), the width-like ones (band, collinearity, gap, NMS distance) with a
    floor of a few pixels; angles do not scale."""

    probability_threshold: float = 0.5  # a probability map is caveline where p > this
    max_line_width_px: float = 14.0  # anything thicker (and over 7 px) is a blob, cut out
    working_max_side_px: int = 480  # larger masks are reduced to this (longest side) first:
    # Hough time grows with the pixel count, and half of 960x540 keeps a 2 px line visible
    hough_votes: int = 25  # accumulator threshold of cv2.HoughLinesP
    min_segment_length_px: float = 25.0
    max_segment_gap_px: float = 8.0  # gap HoughLinesP bridges inside one segment
    merge_angle_deg: float = 6.0  # merge pairs whose acute angle is under this ...
    merge_distance_px: float = 150.0  # ... whose shortest segment-to-segment distance is under this
    merge_collinear_px: float = 8.0  # ... and whose midpoints lie this close to the other line
    max_merge_iterations: int = 8
    vote_band_px: float = 4.0  # mask pixels this close to a line vote for it
    nms_angle_deg: float = 12.0  # a weaker line this close in angle ...
    nms_distance_px: float = 40.0  # ... and in perpendicular distance is a non-maximum
    min_votes_px: float = 150.0  # support (pixel count, probability-weighted) a line needs
    max_lines: int = 8

    def scaled_to(self, width: int, height: int) -> LineParams:
        """These parameters with pixel thresholds scaled from 960x540 to `width` x `height`."""
        scale = math.hypot(width, height) / math.hypot(*REFERENCE_SIZE)
        px_fields = {
            f.name: getattr(self, f.name) * scale
            for f in dataclasses.fields(self)
            if f.name.endswith("_px") and f.name != "working_max_side_px"
        }
        # a line is a few pixels wide in any mask: width-like thresholds keep a floor
        for name, floor_px in _FLOOR_PX.items():
            px_fields[name] = max(px_fields[name], floor_px)
        px_fields["hough_votes"] = max(5, round(self.hough_votes * scale))
        # areas (votes are pixel counts over a band) scale with the square of the length
        px_fields["min_votes_px"] = max(self.min_votes_px * scale * scale, min(self.min_votes_px, 20.0))
        return dataclasses.replace(self, **px_fields)


@dataclass
class Line:
    """A line segment in pixel coordinates with its navigation-relevant description."""

    x1: float
    y1: float
    x2: float
    y2: float
    angle_deg: float
    offset_px: float
    votes: float

    def to_dict(self) -> dict:
        return {
            "x1": round(self.x1, 1),
            "y1": round(self.y1, 1),
            "x2": round(self.x2, 1),
            "y2": round(self.y2, 1),
            "angle_deg": round(self.angle_deg, 2),
            "offset_px": round(self.offset_px, 1),
            "votes": int(round(self.votes)),
        }


@dataclass
class LineResult:
    width: int
    height: int
    dominant: Line | None
    lines: list[Line] = field(default_factory=list)  # all survivors, dominant first

    def to_dict(self, source: str | None = None) -> dict:
        out: dict[str, object] = {"source": source} if source is not None else {}
        out.update(
            width=self.width,
            height=self.height,
            dominant=self.dominant.to_dict() if self.dominant else None,
            lines=[line.to_dict() for line in self.lines],
        )
        return out


# --- geometry ---------------------------------------------------------------------------


def line_angle_deg(x1: float, y1: float, x2: float, y2: float) -> float:
    """Direction of the line through two points, from the +x axis, in [0, 180)."""
    angle = math.degrees(math.atan2(y2 - y1, x2 - x1)) % 180.0
    # a negative angle too small for float resolution at 180 comes out as 180.0: that is 0
    return 0.0 if angle == 180.0 else angle


def line_offset_px(x1: float, y1: float, angle_deg: float, width: int, height: int) -> float:
    """Signed distance from the image centre to the line through (x1, y1) at `angle_deg`;
    positive when the centre lies to the right of the direction (cos a, sin a) on screen."""
    a = math.radians(angle_deg)
    return -math.sin(a) * (width / 2 - x1) + math.cos(a) * (height / 2 - y1)


def acute_angle_deg(a_deg, b_deg):
    """Acute angle between undirected lines (arrays welcome), in [0, 90]."""
    diff = np.abs(np.asarray(a_deg) - np.asarray(b_deg)) % 180.0
    return np.minimum(diff, 180.0 - diff)


def _point_segment_distance_px(px, py, x1, y1, x2, y2):
    """Distance from points to segments (broadcasting numpy arrays)."""
    dx, dy = x2 - x1, y2 - y1
    length_sq = np.maximum(dx * dx + dy * dy, 1e-12)
    t = np.clip(((px - x1) * dx + (py - y1) * dy) / length_sq, 0.0, 1.0)
    return np.hypot(px - (x1 + t * dx), py - (y1 + t * dy))


def segment_distance_px(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest Euclidean distance between segments a (N,4) and b (M,4) -> (N,M); 0 where
    they cross."""
    a = np.asarray(a, np.float64)[:, None, :]
    b = np.asarray(b, np.float64)[None, :, :]
    ax1, ay1, ax2, ay2 = (a[..., i] for i in range(4))
    bx1, by1, bx2, by2 = (b[..., i] for i in range(4))
    distance = np.minimum.reduce(
        [
            _point_segment_distance_px(ax1, ay1, bx1, by1, bx2, by2),
            _point_segment_distance_px(ax2, ay2, bx1, by1, bx2, by2),
            _point_segment_distance_px(bx1, by1, ax1, ay1, ax2, ay2),
            _point_segment_distance_px(bx2, by2, ax1, ay1, ax2, ay2),
        ]
    )

    def side(px, py, x1, y1, x2, y2):
        return np.sign((x2 - x1) * (py - y1) - (y2 - y1) * (px - x1))

    crosses = (side(bx1, by1, ax1, ay1, ax2, ay2) * side(bx2, by2, ax1, ay1, ax2, ay2) < 0) & (
        side(ax1, ay1, bx1, by1, bx2, by2) * side(ax2, ay2, bx1, by1, bx2, by2) < 0
    )
    return np.where(crosses, 0.0, distance)


def _segment_angles_deg(segments: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(segments[:, 3] - segments[:, 1], segments[:, 2] - segments[:, 0])) % 180.0


def _fit_segment(xs, ys, weights) -> tuple[np.ndarray, float]:
    """Weighted total-least-squares line through points, clipped to their extent.
    Returns the segment (x1, y1, x2, y2) oriented along its angle, and the angle in deg."""
    w = weights / max(weights.sum(), 1e-12)
    cx, cy = float((w * xs).sum()), float((w * ys).sum())
    dx, dy = xs - cx, ys - cy
    cov_xx, cov_yy, cov_xy = (w * dx * dx).sum(), (w * dy * dy).sum(), (w * dx * dy).sum()
    angle_rad = 0.5 * math.atan2(2 * cov_xy, cov_xx - cov_yy)  # principal axis
    angle_deg = math.degrees(angle_rad) % 180.0
    ux, uy = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    along = dx * ux + dy * uy
    t0, t1 = float(along.min()), float(along.max())
    return np.array([cx + t0 * ux, cy + t0 * uy, cx + t1 * ux, cy + t1 * uy]), angle_deg


# --- pipeline steps ---------------------------------------------------------------------


def clean_mask(mask: np.ndarray, params: LineParams) -> tuple[np.ndarray, np.ndarray]:
    """Binary caveline pixels (uint8 0/255) with blobs removed, and per-pixel vote weights
    (float32: the probability for a probability map, 1 for a binary mask)."""
    mask = np.asarray(mask)
    if mask.ndim == 3:
        mask = mask.max(axis=2)
    if np.issubdtype(mask.dtype, np.floating):
        weights = np.clip(mask, 0.0, 1.0).astype(np.float32)
        binary = (weights > params.probability_threshold).astype(np.uint8) * 255
    else:
        binary = (mask > 0).astype(np.uint8) * 255
        weights = (binary > 0).astype(np.float32)
    # at least 7 px: in a small mask a line is often wider than its scaled share of 960x540
    kernel_px = max(7, int(params.max_line_width_px)) | 1
    if binary.any():
        # an opening with a kernel wider than any caveline keeps exactly the blobs
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (kernel_px, kernel_px))
        blobs = cv2.morphologyEx(binary, cv2.MORPH_OPEN, kernel)
        blobs = cv2.dilate(blobs, cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3)))  # blob rims
        binary = cv2.subtract(binary, blobs)
    return binary, weights


def find_segments(binary: np.ndarray, params: LineParams) -> np.ndarray:
    """Candidate segments (N,4) float64 x1,y1,x2,y2 by the probabilistic Hough transform."""
    segments = cv2.HoughLinesP(
        binary,
        rho=1,
        theta=np.pi / 180,
        threshold=params.hough_votes,
        minLineLength=params.min_segment_length_px,
        maxLineGap=params.max_segment_gap_px,
    )
    if segments is None:
        return np.zeros((0, 4))
    return segments.reshape(-1, 4).astype(np.float64)


def merge_segments(segments: np.ndarray, params: LineParams) -> np.ndarray:
    """Iteratively merge segment pairs that are nearly parallel (acute angle <
    merge_angle_deg), close (segment-to-segment distance < merge_distance_px) and collinear
    (each midpoint within merge_collinear_px of the other's line). A merged pair is replaced
    by the length-weighted fit through its endpoints, spanning them all."""
    segments = np.asarray(segments, np.float64).reshape(-1, 4)
    for _ in range(params.max_merge_iterations):
        if len(segments) < 2:
            break
        lengths = np.hypot(segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1])
        segments = segments[np.argsort(-lengths)]
        lengths = np.sort(lengths)[::-1]
        compatible = _mergeable(segments, params)
        alive = np.ones(len(segments), bool)
        merged = []
        for i in range(len(segments)):
            if not alive[i]:
                continue
            group = np.flatnonzero(compatible[i] & alive)
            group = np.union1d(group, [i])
            alive[group] = False
            if len(group) == 1:
                merged.append(segments[i])
                continue
            ends = segments[group].reshape(-1, 2)  # both endpoints of every member
            seg, _ = _fit_segment(ends[:, 0], ends[:, 1], np.repeat(lengths[group], 2))
            merged.append(seg)
        changed = len(merged) < len(segments)
        segments = np.array(merged)
        if not changed:
            break
    return segments


def _mergeable(segments: np.ndarray, params: LineParams) -> np.ndarray:
    angles = _segment_angles_deg(segments)
    close_in_angle = acute_angle_deg(angles[:, None], angles[None, :]) < params.merge_angle_deg
    close = segment_distance_px(segments, segments) < params.merge_distance_px
    # perpendicular distance of each midpoint to every other segment's infinite line
    mx, my = (segments[:, 0] + segments[:, 2]) / 2, (segments[:, 1] + segments[:, 3]) / 2
    nx, ny = -np.sin(np.radians(angles)), np.cos(np.radians(angles))
    perp = np.abs(
        nx[None, :] * (mx[:, None] - segments[None, :, 0]) + ny[None, :] * (my[:, None] - segments[None, :, 1])
    )
    collinear = np.maximum(perp, perp.T) < params.merge_collinear_px
    compatible = close_in_angle & close & collinear
    np.fill_diagonal(compatible, False)
    return compatible


def vote_lines(
    segments: np.ndarray, xs: np.ndarray, ys: np.ndarray, weights: np.ndarray, params: LineParams
) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Support of each segment from caveline pixels (xs, ys, weights) within vote_band_px of
    it, then non-maxima suppression: greedily keep the best-supported line, drop the weaker
    near-duplicates (close in angle and perpendicular distance), and let a pixel vote only
    for the first kept line that claims it, so a spur next to the line cannot borrow the
    line's own pixels. Returns the survivors, strongest first, as (segment, votes, boolean
    selection of its band pixels)."""
    in_band = [_point_segment_distance_px(xs, ys, *seg) <= params.vote_band_px for seg in segments]
    claimed = np.zeros(len(xs), bool)
    remaining = list(range(len(segments)))
    kept: list[tuple[np.ndarray, float, np.ndarray]] = []
    while remaining and len(kept) < params.max_lines:
        votes = [float(weights[in_band[i] & ~claimed].sum()) for i in remaining]
        best = int(np.argmax(votes))
        if votes[best] < params.min_votes_px:
            break
        i = remaining.pop(best)
        if any(_near_duplicate(segments[i], other, params) for other, _, _ in kept):
            continue
        kept.append((segments[i], votes[best], in_band[i]))
        claimed |= in_band[i]
    return kept


def _near_duplicate(seg: np.ndarray, stronger: np.ndarray, params: LineParams) -> bool:
    angle_a = line_angle_deg(*seg)
    angle_b = line_angle_deg(*stronger)
    if acute_angle_deg(angle_a, angle_b) >= params.nms_angle_deg:
        return False
    # perpendicular distance of the weaker segment's midpoint to the stronger infinite line
    mx, my = (seg[0] + seg[2]) / 2, (seg[1] + seg[3]) / 2
    a = math.radians(angle_b)
    perp = abs(-math.sin(a) * (mx - stronger[0]) + math.cos(a) * (my - stronger[1]))
    return perp < params.nms_distance_px


def detect_lines(mask: np.ndarray, params: LineParams | None = None) -> LineResult:
    """Caveline lines of one mask: a binary mask (any non-zero pixel is caveline, HxW or
    HxWx3) or a float probability map in [0, 1]. Thresholds in `params` are given at 960x540
    and scaled to the mask's size. Coordinates are pixels of `mask`."""
    params = params or LineParams()
    mask = np.asarray(mask)
    height, width = mask.shape[:2]
    # very large masks are reduced first: Hough time grows with the pixel count
    shrink = min(1.0, params.working_max_side_px / max(width, height))
    if shrink < 1.0:
        small = (max(1, round(width * shrink)), max(1, round(height * shrink)))
        work = cv2.resize(mask.astype(np.float32) if mask.dtype == bool else mask, small, interpolation=cv2.INTER_AREA)
        if not np.issubdtype(mask.dtype, np.floating):
            work = (work > 0).astype(np.uint8)  # keep thin lines that area-averaging dims
    else:
        work = mask
    work_h, work_w = work.shape[:2]
    scaled = params.scaled_to(work_w, work_h)

    binary, weights = clean_mask(work, scaled)
    segments = merge_segments(find_segments(binary, scaled), scaled)
    if len(segments) == 0:
        return LineResult(width, height, None, [])
    points = cv2.findNonZero(binary).reshape(-1, 2)
    xs, ys = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    point_weights = weights[points[:, 1], points[:, 0]].astype(np.float64)
    survivors = vote_lines(segments, xs, ys, point_weights, scaled)

    lines = []
    sx, sy = width / work_w, height / work_h
    for _seg, votes, in_band in survivors:
        refined, _ = _fit_segment(xs[in_band], ys[in_band], point_weights[in_band])
        # a Hough segment may run along one edge of a thick line: refit once more to the
        # pixels around the first fit, which is centred
        in_band = _point_segment_distance_px(xs, ys, *refined) <= scaled.vote_band_px
        if in_band.sum() >= 2:
            refined, _ = _fit_segment(xs[in_band], ys[in_band], point_weights[in_band])
        # pixel centres: index i covers [i, i+1) in the working image
        x1, y1, x2, y2 = (
            (refined[0] + 0.5) * sx - 0.5,
            (refined[1] + 0.5) * sy - 0.5,
            (refined[2] + 0.5) * sx - 0.5,
            (refined[3] + 0.5) * sy - 0.5,
        )
        angle = line_angle_deg(x1, y1, x2, y2)
        # keep (x1, y1) -> (x2, y2) along (cos angle, sin angle)
        if (x2 - x1) * math.cos(math.radians(angle)) + (y2 - y1) * math.sin(math.radians(angle)) < 0:
            x1, y1, x2, y2 = x2, y2, x1, y1
        offset = line_offset_px(x1, y1, angle, width, height)
        lines.append(
            Line(
                float(x1),
                float(y1),
                float(x2),
                float(y2),
                float(angle),
                float(offset),
                float(votes / (shrink * shrink)),
            )
        )
    return LineResult(width, height, lines[0] if lines else None, lines)


# No caveline covers this much of a forward camera's view; a mask that does is the detector
# failing (glare, silt), and fitting lines to it costs seconds per frame for noise.
MAX_MASK_SHARE = 0.15


def lines_to_steer_by(
    mask: np.ndarray, params: LineParams | None = None, max_mask_share: float = MAX_MASK_SHARE
) -> LineResult:
    """`detect_lines`, except that a mask covering more than `max_mask_share` of the frame gives
    no line at all. Share of a probability map: pixels above params.probability_threshold; of a
    binary mask: non-zero pixels.

        >>> flooded = np.ones((54, 96), np.uint8)
        >>> lines_to_steer_by(flooded).dominant is None
        True
    """
    params = params or LineParams()
    caveline = mask > params.probability_threshold if mask.dtype.kind == "f" else mask > 0
    if float(np.mean(caveline)) > max_mask_share:
        return LineResult(mask.shape[1], mask.shape[0], None, [])
    return detect_lines(mask, params)
