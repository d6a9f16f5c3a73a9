"""Drawing and field helpers the renderer's steps share: colour, noise, anti-aliased shapes,
sparse compositing, quarter-resolution fields, and the distance of pixels to a polyline.

Everything works in pixels of the frame being rendered; colours are linear RGB float32 unless a
name says sRGB.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

AA_SHIFT = 4  # OpenCV draws at 1/16 px precision
AA_ONE = 1 << AA_SHIFT


def linear(rgb) -> np.ndarray:
    """sRGB-ish colour to the linear light we render in (the tone curve at the end is a sqrt)."""
    return np.square(np.asarray(rgb, np.float32))


def value_noise(rng, size, cells_x: float) -> np.ndarray:
    """Smooth noise in [0, 1] with about `cells_x` blobs across the width, as a (h, w) array."""
    w, h = size
    gw = int(np.clip(round(cells_x), 2, max(2, w // 2)))
    gh = int(np.clip(round(cells_x * h / w), 2, max(2, h // 2)))
    return cv2.resize(rng.random((gh, gw), dtype=np.float32), (w, h), interpolation=cv2.INTER_CUBIC)


def fractal_noise(rng, size, cells: tuple[float, ...], persistence: float = 0.55) -> np.ndarray:
    """Sum of value-noise octaves, roughly zero mean and unit spread."""
    total = np.zeros((size[1], size[0]), np.float32)
    amp, norm, mean = 1.0, 0.0, 0.0
    for c in cells:
        total += amp * value_noise(rng, size, c)
        norm += amp * amp
        mean += 0.5 * amp
        amp *= persistence
    return (total - mean) * (1.0 / (0.25 * math.sqrt(norm)))


def to_fixed(points: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(points) * AA_ONE).astype(np.int32).reshape(-1, 1, 2)


def draw_polyline(canvas, points, thickness: int, value=255, antialias=True):
    cv2.polylines(
        canvas,
        [to_fixed(points)],
        False,
        value,
        int(thickness),
        cv2.LINE_AA if antialias else cv2.LINE_8,
        shift=AA_SHIFT,
    )


def fill_polygon(canvas, points, value=255, antialias=True):
    cv2.fillPoly(canvas, [to_fixed(points)], value, cv2.LINE_AA if antialias else cv2.LINE_8, shift=AA_SHIFT)


def fill_circle(canvas, centre, radius_px: float, value=255, antialias=True):
    c = tuple(int(v) for v in np.round(np.asarray(centre) * AA_ONE))
    cv2.circle(canvas, c, int(radius_px * AA_ONE), value, -1, cv2.LINE_AA if antialias else cv2.LINE_8, AA_SHIFT)


def nonzero(layer_u8):
    """(ys, xs) of the non-zero pixels; OpenCV's scan is ~10x faster than np.nonzero."""
    found = cv2.findNonZero(layer_u8)
    if found is None:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    found = found.reshape(-1, 2)
    return found[:, 1].astype(np.intp), found[:, 0].astype(np.intp)


def composite(image, ys, xs, alpha, colour):
    """Lay Nx3 `colour` over `image` at pixels (ys, xs) with opacity `alpha` (N,) in [0, 1]."""
    if len(ys):
        under = image[ys, xs]
        image[ys, xs] = under + alpha[:, None] * (colour - under)


def composite_layer(image, coverage_u8, colour_rgb):
    """Lay one colour (3,) or per-pixel colours (h, w, 3) over `image` where `coverage_u8` > 0."""
    ys, xs = nonzero(coverage_u8)
    colour = colour_rgb[ys, xs] if np.ndim(colour_rgb) == 3 else np.asarray(colour_rgb, np.float32)
    composite(image, ys, xs, coverage_u8[ys, xs].astype(np.float32) * (1 / 255), colour)
    return ys, xs


class LowRes:
    """Smooth fields live on a quarter-resolution grid; this samples them at full-res pixels
    (bilinear, the same convention as cv2.resize) or enlarges them."""

    def __init__(self, w, h):
        self.w, self.h = w, h
        self.lw, self.lh = max(8, w // 4), max(8, h // 4)
        yy, xx = np.mgrid[0 : self.lh, 0 : self.lw].astype(np.float32)
        self.x = (xx + 0.5) * (w / self.lw) - 0.5  # pixel coordinates of the grid points
        self.y = (yy + 0.5) * (h / self.lh) - 0.5

    def full(self, field):
        return cv2.resize(field, (self.w, self.h), interpolation=cv2.INTER_LINEAR)

    def at(self, field, ys, xs, nearest=False):
        if nearest:  # for large areas; smooth fields barely change across one grid cell
            return field[
                np.minimum(ys * self.lh // self.h, self.lh - 1), np.minimum(xs * self.lw // self.w, self.lw - 1)
            ]
        fx = np.clip((xs + 0.5) * (self.lw / self.w) - 0.5, 0, self.lw - 1.001)
        fy = np.clip((ys + 0.5) * (self.lh / self.h) - 0.5, 0, self.lh - 1.001)
        x0, y0 = fx.astype(np.intp), fy.astype(np.intp)
        tx, ty = (fx - x0).astype(np.float32), (fy - y0).astype(np.float32)
        if field.ndim == 3:
            tx, ty = tx[:, None], ty[:, None]
        top = field[y0, x0] * (1 - tx) + field[y0, x0 + 1] * tx
        bottom = field[y0 + 1, x0] * (1 - tx) + field[y0 + 1, x0 + 1] * tx
        return top * (1 - ty) + bottom * ty


def point_along(points, fraction):
    """Point and unit direction at `fraction` of the polyline's length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    target = fraction * cum[-1]
    i = int(np.clip(np.searchsorted(cum, target) - 1, 0, len(seg) - 1))
    d = (points[i + 1] - points[i]) / max(seg[i], 1e-6)
    return points[i] + d * (target - cum[i]), d


def polyline_length(points) -> float:
    return float(np.linalg.norm(np.diff(np.asarray(points, np.float64), axis=0), axis=1).sum())


def polyline_band(points, half_band_px: float, shape):
    """Pixels within about `half_band_px` of a polyline, with their exact distance to it.

    Each segment is rasterised with its index as the value, so a pixel is measured against its own
    segment and the two beside it (a bend's inner side belongs to either) instead of all of them;
    for that to hold, points closer together than the band is wide are merged first.
    Returns (ys, xs, across_px signed distance, along_px arc length at the foot of the
    perpendicular). A point at (5, 3) over the segment (0, 0)-(10, 0) has across 3 and along 5.
    """
    thickness = int(math.ceil(2 * half_band_px)) + 2
    points = _thin_out(np.asarray(points, np.float32), thickness)
    n = len(points) - 1
    if n > 250:  # the label image is uint8
        raise ValueError("polyline_band: at most 250 segments")
    h, w = shape
    labels = np.zeros((h, w), np.uint8)
    fixed = to_fixed(points).reshape(-1, 2)
    for i in range(n):  # a later segment overwrites an earlier one where they meet; both are checked below
        cv2.line(labels, tuple(fixed[i]), tuple(fixed[i + 1]), i + 1, thickness, cv2.LINE_8, AA_SHIFT)
    ys, xs = nonzero(labels)
    seg = labels[ys, xs].astype(np.intp) - 1
    px = np.stack([xs, ys], 1).astype(np.float32)
    starts, vec = points[:-1], np.diff(points, axis=0)
    seg_len = np.maximum(np.linalg.norm(vec, axis=1), 1e-6)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)]).astype(np.float32)
    best_d = np.full(len(ys), np.inf, np.float32)
    across = np.zeros(len(ys), np.float32)
    along = np.zeros(len(ys), np.float32)
    for shift in (0, -1, 1):
        s = np.clip(seg + shift, 0, n - 1)
        rel = px - starts[s]
        t = np.clip((rel * vec[s]).sum(1) / (seg_len[s] ** 2), 0, 1)
        foot = rel - vec[s] * t[:, None]
        d = np.hypot(foot[:, 0], foot[:, 1])
        better = d < best_d
        best_d[better] = d[better]
        cross = (vec[s, 0] * rel[:, 1] - vec[s, 1] * rel[:, 0]) / seg_len[s]
        across[better] = np.sign(cross[better]) * d[better]
        along[better] = cum[s[better]] + t[better] * seg_len[s[better]]
    keep = best_d <= half_band_px
    return ys[keep], xs[keep], across[keep], along[keep]


def _thin_out(points, min_step_px: float):
    """Drop points until consecutive ones are at least `min_step_px` apart (the ends stay)."""
    keep = [0]
    for i in range(1, len(points) - 1):
        if np.hypot(*(points[i] - points[keep[-1]])) >= min_step_px:
            keep.append(i)
    if len(points) > 1:
        if len(keep) > 1 and np.hypot(*(points[-1] - points[keep[-1]])) < min_step_px:
            keep.pop()
        keep.append(len(points) - 1)
    return points[keep]


def rock_blob(rng, centre, radius, n=28):
    """An irregular rock outline: a circle whose radius wobbles at two scales."""
    angles = np.linspace(0, 2 * math.pi, n, endpoint=False) + rng.uniform(0, 0.2)
    wobble = 0.25 * np.sin(angles * rng.integers(2, 4) + rng.uniform(0, 6.3)) + rng.uniform(-0.12, 0.12, n)
    radii = radius * (1 + wobble)
    return np.stack([centre[0] + radii * np.cos(angles), centre[1] + radii * np.sin(angles)], 1)


def arrow_polygon(tip, direction, length, half_width):
    normal = np.array([-direction[1], direction[0]])
    back = tip - direction * length
    notch = tip - direction * length * 0.7
    return np.array([tip, back + normal * half_width, notch, back - normal * half_width], np.float32)


def ellipse_polygon(centre, axes_px, angle_rad: float, n: int = 24) -> np.ndarray:
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    x, y = axes_px[0] * np.cos(t), axes_px[1] * np.sin(t)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.stack([centre[0] + c * x - s * y, centre[1] + s * x + c * y], 1).astype(np.float32)
