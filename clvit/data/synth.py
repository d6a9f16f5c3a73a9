"""Procedural stand-in for the paper's cave footage (the real Florida/Mexico/Spain frames are not public).

A frame is a cave lit only by the robot's lamp: dark rock with texture at several scales, a light
cone with fall-off, the passage receding into darkness, water colour cast and haze, backscatter,
blur, sensor noise and JPEG artefacts. Through it runs one caveline (a sagging curve at any angle,
possibly hidden in part by rock in front, possibly leaving the lit area) carrying arrows and
cookies. The site styles follow the paper's Fig. 3:

    florida  thin (2-4 px at 960 wide) grey/off-white line that blends with the rock
    mexico   thick yellow line over decorated rock (stalactites, stalagmites, columns)
    spain    thick orange line

and `challenge` is the paper's CL-Challenge set: one of CHALLENGE_CONDITIONS per frame.

The mask is drawn with the same polyline and thickness as the visible line, minus whatever covers
it (markers, rock in front). Every frame has its own generator seeded by (seed, site, index), so a
frame does not depend on how many others are rendered, and the same seed gives identical files.

    >>> image, mask, meta = render_frame("mexico", np.random.default_rng(0), size=(320, 180))
    >>> image.shape, mask.shape, meta["width_px"] >= 2
    ((180, 320, 3), (180, 320), True)

Speed: smooth fields (lamp cone, distance, water) are computed at quarter resolution, the line,
markers and occluders touch only their own pixels; bench/synth_speed.py measures frames/s.
"""

from __future__ import annotations

import functools
import json
import math
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ClvitError
from ..io import write_bytes, write_image, write_text

SITES = ("florida", "mexico", "spain")
CHALLENGE_SITE = "challenge"
CHALLENGE_CONDITIONS = ("low_contrast", "over_saturation", "shadow", "outside_light", "scattering")
MIN_LINE_PX = 2          # thinner masks vanish when a dataset is resized for training
MAX_SIDE_PX = 4096
PREVIEW_FRAMES_PER_SITE = 3
_AA_SHIFT = 4            # OpenCV draws at 1/16 px precision
_AA_ONE = 1 << _AA_SHIFT


@dataclass(frozen=True)
class SiteStyle:
    """What sets one cave apart. Colours are sRGB in [0, 1]; widths are px in a 960 px wide frame."""

    rock_light: tuple[float, float, float]
    rock_dark: tuple[float, float, float]
    water_attenuation_per_m: tuple[float, float, float]  # red goes first: distant rock turns blue-green
    haze: tuple[float, float, float]
    line_colours: tuple[tuple[float, float, float], ...]
    line_width_px_at_960: tuple[float, float]
    line_brightness: tuple[float, float]  # range of the line's albedo scale: old lines darken
    stalactites: tuple[int, int]
    columns: tuple[int, int]
    flowstone: float  # strength of vertical streaks on the walls
    speleothem_colour: tuple[float, float, float]


SITE_STYLES = {
    "florida": SiteStyle(
        rock_light=(0.60, 0.54, 0.44), rock_dark=(0.30, 0.26, 0.20),
        water_attenuation_per_m=(0.24, 0.11, 0.20), haze=(0.30, 0.34, 0.24),
        line_colours=((0.80, 0.80, 0.75), (0.68, 0.68, 0.64), (0.76, 0.73, 0.62), (0.88, 0.88, 0.85)),
        line_width_px_at_960=(2.0, 4.0), line_brightness=(0.45, 0.95), stalactites=(0, 2), columns=(0, 0), flowstone=0.1,
        speleothem_colour=(0.62, 0.58, 0.50),
    ),
    "mexico": SiteStyle(
        rock_light=(0.86, 0.83, 0.75), rock_dark=(0.62, 0.58, 0.50),
        water_attenuation_per_m=(0.22, 0.07, 0.05), haze=(0.18, 0.30, 0.40),
        line_colours=((0.96, 0.86, 0.14), (0.92, 0.78, 0.18), (0.98, 0.92, 0.30)),
        line_width_px_at_960=(6.0, 11.0), line_brightness=(0.75, 1.05), stalactites=(6, 20), columns=(1, 3), flowstone=0.35,
        speleothem_colour=(0.88, 0.85, 0.78),
    ),
    "spain": SiteStyle(
        rock_light=(0.54, 0.49, 0.44), rock_dark=(0.34, 0.26, 0.20),
        water_attenuation_per_m=(0.20, 0.09, 0.12), haze=(0.24, 0.31, 0.30),
        line_colours=((1.00, 0.50, 0.10), (0.96, 0.40, 0.08), (1.00, 0.58, 0.16)),
        line_width_px_at_960=(5.0, 10.0), line_brightness=(0.75, 1.05), stalactites=(0, 4), columns=(0, 1), flowstone=0.15,
        speleothem_colour=(0.64, 0.58, 0.50),
    ),
}

MARKER_COLOURS = ((0.12, 0.12, 0.12), (0.95, 0.45, 0.08), (0.95, 0.95, 0.92), (0.15, 0.35, 0.80),
                  (0.85, 0.12, 0.10), (0.95, 0.85, 0.15))


def frame_rng(seed: int, site: str, index: int) -> np.random.Generator:
    """The generator of one frame: depends on (seed, site, index) only, never on the frame count."""
    return np.random.default_rng([seed, zlib.crc32(site.encode()), index])


# --------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------

def _linear(rgb) -> np.ndarray:
    """sRGB-ish colour to the linear light we render in (the tone curve at the end is a sqrt)."""
    return np.square(np.asarray(rgb, np.float32))


def _value_noise(rng, size, cells_x: float) -> np.ndarray:
    """Smooth noise in [0, 1] with about `cells_x` blobs across the width, as a (h, w) array."""
    w, h = size
    gw = int(np.clip(round(cells_x), 2, max(2, w // 2)))
    gh = int(np.clip(round(cells_x * h / w), 2, max(2, h // 2)))
    return cv2.resize(rng.random((gh, gw), dtype=np.float32), (w, h), interpolation=cv2.INTER_CUBIC)


def _fractal_noise(rng, size, cells: tuple[float, ...], persistence: float = 0.55) -> np.ndarray:
    """Sum of value-noise octaves, roughly zero mean and unit spread."""
    total = np.zeros((size[1], size[0]), np.float32)
    amp, norm, mean = 1.0, 0.0, 0.0
    for c in cells:
        total += amp * _value_noise(rng, size, c)
        norm += amp * amp
        mean += 0.5 * amp
        amp *= persistence
    return (total - mean) * (1.0 / (0.25 * math.sqrt(norm)))


@functools.lru_cache(maxsize=2)
def _noise_bank(width: int, height: int) -> np.ndarray:
    """Gaussian sensor noise for frames of this size plus 256 spare rows, made once: drawing 1.5 M normal
    numbers per frame would cost more than the rest of the renderer."""
    rng = np.random.default_rng(0x5EED)
    return rng.standard_normal((height + 256, width, 3), dtype=np.float32)


def _to_fixed(points: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(points) * _AA_ONE).astype(np.int32).reshape(-1, 1, 2)


def _draw_polyline(canvas, points, thickness: int, value=255, antialias=True):
    cv2.polylines(canvas, [_to_fixed(points)], False, value, int(thickness),
                  cv2.LINE_AA if antialias else cv2.LINE_8, shift=_AA_SHIFT)


def _fill_polygon(canvas, points, value=255, antialias=True):
    cv2.fillPoly(canvas, [_to_fixed(points)], value, cv2.LINE_AA if antialias else cv2.LINE_8,
                 shift=_AA_SHIFT)


def _nonzero(layer_u8):
    """(ys, xs) of the non-zero pixels; OpenCV's scan is ~10x faster than np.nonzero."""
    found = cv2.findNonZero(layer_u8)
    if found is None:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    found = found.reshape(-1, 2)
    return found[:, 1].astype(np.intp), found[:, 0].astype(np.intp)


def _composite(image, ys, xs, alpha, colour):
    """Lay Nx3 `colour` over `image` at pixels (ys, xs) with opacity `alpha` (N,) in [0, 1]."""
    if len(ys):
        under = image[ys, xs]
        image[ys, xs] = under + alpha[:, None] * (colour - under)


_SPECK_RGB = _linear((0.85, 0.92, 0.95))


def _add_specks(image, ys, xs, brightness, sigma_px):
    """Add small Gaussian dots (backscatter) at (ys, xs) without touching the rest of the frame."""
    r = max(1, int(math.ceil(2 * sigma_px)))
    oy, ox = np.mgrid[-r:r + 1, -r:r + 1]
    weights = np.exp(-(oy * oy + ox * ox) / (2 * sigma_px * sigma_px)).astype(np.float32).ravel()
    h, w = image.shape[:2]
    yy = np.clip(ys[:, None] + oy.ravel()[None, :], 0, h - 1).ravel()
    xx = np.clip(xs[:, None] + ox.ravel()[None, :], 0, w - 1).ravel()
    values = (brightness[:, None] * weights[None, :]).ravel()[:, None] * _SPECK_RGB
    np.add.at(image, (yy, xx), values)


class _LowRes:
    """Smooth fields live on a quarter-resolution grid; this samples them at full-res pixels
    (bilinear, the same convention as cv2.resize) or enlarges them."""

    def __init__(self, w, h):
        self.w, self.h = w, h
        self.lw, self.lh = max(8, w // 4), max(8, h // 4)
        yy, xx = np.mgrid[0:self.lh, 0:self.lw].astype(np.float32)
        self.x = (xx + 0.5) * (w / self.lw) - 0.5  # pixel coordinates of the grid points
        self.y = (yy + 0.5) * (h / self.lh) - 0.5

    def full(self, field):
        return cv2.resize(field, (self.w, self.h), interpolation=cv2.INTER_LINEAR)

    def at(self, field, ys, xs, nearest=False):
        if nearest:  # for large areas; smooth fields barely change across one grid cell
            return field[np.minimum(ys * self.lh // self.h, self.lh - 1), np.minimum(xs * self.lw // self.w, self.lw - 1)]
        fx = np.clip((xs + 0.5) * (self.lw / self.w) - 0.5, 0, self.lw - 1.001)
        fy = np.clip((ys + 0.5) * (self.lh / self.h) - 0.5, 0, self.lh - 1.001)
        x0, y0 = fx.astype(np.intp), fy.astype(np.intp)
        tx, ty = (fx - x0).astype(np.float32), (fy - y0).astype(np.float32)
        if field.ndim == 3:
            tx, ty = tx[:, None], ty[:, None]
        top = field[y0, x0] * (1 - tx) + field[y0, x0 + 1] * tx
        bottom = field[y0 + 1, x0] * (1 - tx) + field[y0 + 1, x0 + 1] * tx
        return top * (1 - ty) + bottom * ty


# --------------------------------------------------------------------------------------------
# Scene pieces
# --------------------------------------------------------------------------------------------

def _caveline_points(rng, w, h) -> np.ndarray:
    """Visible part of one sagging line (quadratic sag, like a catenary) as Nx2 px points."""
    diag = math.hypot(w, h)
    centre = np.array([rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h])
    angle = rng.uniform(0, math.pi)
    direction = np.array([math.cos(angle), math.sin(angle)])
    start = centre - direction * diag * rng.uniform(0.8, 1.4)
    end = centre + direction * diag * (rng.uniform(0.15, 0.35) if rng.random() < 0.12  # tie-off in view
                                       else rng.uniform(0.8, 1.4))
    normal = np.array([-direction[1], direction[0]])
    if normal[1] < 0:  # gravity pulls the sag down the image
        normal = -normal
    t = np.linspace(0.0, 1.0, 1200)[:, None]
    sag = rng.uniform(0.0, 0.07) * np.linalg.norm(end - start)
    dense = start + (end - start) * t + normal * (sag * 4 * t * (1 - t))
    inside = (dense[:, 0] >= 0) & (dense[:, 0] <= w - 1) & (dense[:, 1] >= 0) & (dense[:, 1] <= h - 1)
    idx = np.flatnonzero(inside)
    visible = dense[max(idx[0] - 1, 0):min(idx[-1] + 1, len(dense) - 1) + 1]
    keep = list(range(0, len(visible), max(1, len(visible) // 40)))
    if keep[-1] != len(visible) - 1:
        keep.append(len(visible) - 1)
    pts = visible[keep]
    pts[:, 0] = np.clip(pts[:, 0], 0, w - 1)
    pts[:, 1] = np.clip(pts[:, 1], 0, h - 1)
    return pts.astype(np.float32)


def _point_along(points, fraction):
    """Point and unit direction at `fraction` of the polyline's length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    target = fraction * cum[-1]
    i = int(np.clip(np.searchsorted(cum, target) - 1, 0, len(seg) - 1))
    d = (points[i + 1] - points[i]) / max(seg[i], 1e-6)
    return points[i] + d * (target - cum[i]), d


def _speleothems(rng, w, h, style: SiteStyle, scale):
    """Stalactites, stalagmites and columns. Returns (layer uint8 coverage of those behind the line,
    polygons of the columns standing in front of it)."""
    layer = np.zeros((h, w), np.uint8)
    front = []
    ceiling = rng.uniform(-0.1, 0.2) * h
    for _ in range(int(rng.integers(style.stalactites[0], style.stalactites[1] + 1))):
        x = rng.uniform(0, w)
        half = rng.uniform(3, 20) * scale + 0.6
        length = rng.uniform(0.05, 0.4) * h
        from_floor = rng.random() < 0.3
        base_y = h + rng.uniform(0, 0.1) * h if from_floor else ceiling + rng.uniform(-0.05, 0.05) * h
        tip_y = base_y - length if from_floor else base_y + length
        ts = np.linspace(0, 1, 7)
        widths = half * (1 - ts) ** rng.uniform(0.6, 1.4) * rng.uniform(0.85, 1.15, 7)
        ys = base_y + (tip_y - base_y) * ts
        xs = x + rng.uniform(-0.4, 0.4) * half * ts ** 2
        poly = np.concatenate([np.stack([xs - widths, ys], 1), np.stack([xs + widths, ys], 1)[::-1]])
        _fill_polygon(layer, poly)
    for _ in range(int(rng.integers(style.columns[0], style.columns[1] + 1))):
        x = rng.uniform(0.05, 0.95) * w
        waist = rng.uniform(8, 36) * scale + 1
        ys = np.linspace(-0.05 * h, 1.05 * h, 11)
        u = np.abs(np.linspace(-1, 1, 11))
        widths = waist * (1 + 1.8 * u ** 2) * rng.uniform(0.85, 1.15, 11)
        xs = x + np.cumsum(rng.normal(0, 0.12 * waist, 11))
        poly = np.concatenate([np.stack([xs - widths, ys], 1), np.stack([xs + widths, ys], 1)[::-1]])
        if rng.random() < 0.35:
            front.append(poly.astype(np.float32))
        else:
            _fill_polygon(layer, poly)
    return layer, front


def _rock_blob(rng, centre, radius, n=28):
    """An irregular rock outline: a circle whose radius wobbles at two scales."""
    angles = np.linspace(0, 2 * math.pi, n, endpoint=False) + rng.uniform(0, 0.2)
    wobble = (0.25 * np.sin(angles * rng.integers(2, 4) + rng.uniform(0, 6.3))
              + rng.uniform(-0.12, 0.12, n))
    radii = radius * (1 + wobble)
    return np.stack([centre[0] + radii * np.cos(angles), centre[1] + radii * np.sin(angles)], 1)


def _arrow_polygon(tip, direction, length, half_width):
    normal = np.array([-direction[1], direction[0]])
    back = tip - direction * length
    notch = tip - direction * length * 0.7
    return np.array([tip, back + normal * half_width, notch, back - normal * half_width], np.float32)


# --------------------------------------------------------------------------------------------
# One frame
# --------------------------------------------------------------------------------------------

def render_frame(style: str, rng: np.random.Generator, size=(960, 540), condition: str | None = None):
    """Render one frame of a site style ('florida', 'mexico', 'spain' or 'challenge').

    Returns (image RGB uint8 HxWx3 - with the JPEG artefacts a camera leaves, mask uint8 HxW in
    {0, 1}, meta dict: the line's visible polyline `points` [[x, y], ...] in px, `width_px`,
    `markers`, `condition`, ...). For 'challenge' a `condition` from CHALLENGE_CONDITIONS may be
    given, else one is drawn.
    """
    _, image, mask, meta = _render(style, rng, size, condition)
    return image, mask, meta


def _render(style, rng, size, condition):
    """render_frame, plus the JPEG bytes so the dataset writer stores exactly what it returns."""
    w, h = (int(v) for v in size)
    if style == CHALLENGE_SITE:
        if condition is None:
            condition = CHALLENGE_CONDITIONS[int(rng.integers(len(CHALLENGE_CONDITIONS)))]
        if condition not in CHALLENGE_CONDITIONS:
            raise ClvitError(f"condition {condition!r}: unknown (known: {', '.join(CHALLENGE_CONDITIONS)})")
        site = SITES[int(rng.integers(len(SITES)))]
    elif style in SITES:
        condition, site = None, style
    else:
        raise ClvitError(f"site {style!r}: unknown (known: {', '.join(SITES + (CHALLENGE_SITE,))})")
    frame = _Frame(site, condition, rng, w, h)
    frame.lamp_and_water()
    frame.rock()
    frame.line_shadow()
    frame.caveline()
    frame.markers()
    frame.occluders()
    frame.backscatter()
    jpeg, image = frame.camera()
    return jpeg, image, frame.mask, frame.meta()


class _Frame:
    """One frame under construction. The steps run in _render's order, each adding a layer on
    `self.image` (linear RGB float32) in the order things stand from the wall to the camera."""

    def __init__(self, site: str, condition: str | None, rng: np.random.Generator, w: int, h: int):
        self.site, self.condition, self.rng = site, condition, rng
        self.st = SITE_STYLES[site]
        self.w, self.h = w, h
        self.scale = w / 960.0
        self.tex = max(self.scale, 0.25)  # texture detail shrinks with the frame, down to what small frames hold
        self.low = _LowRes(w, h)
        self.lsize = (self.low.lw, self.low.lh)
        # the caveline's geometry first: the lamp and the challenge conditions are placed around it
        self.points = _caveline_points(rng, w, h)
        self.width_px = max(MIN_LINE_PX, int(round(rng.uniform(*self.st.line_width_px_at_960) * self.scale)))
        chord = self.points[-1] - self.points[0]
        self.axis = (chord / max(float(np.linalg.norm(chord)), 1e-6)).astype(np.float32)
        self.normal = np.array([-self.axis[1], self.axis[0]], np.float32)
        self.markers_meta, self.shadow_offset, self.occluded = [], None, False

    def lamp_and_water(self):
        """Lamp cone (mostly pointed near the line: the pilot follows it), the passage's distance
        map, and from them how much lamp light comes back from the walls and from the line."""
        rng, w, h, low, cond = self.rng, self.w, self.h, self.low, self.condition
        self.radius = rng.uniform(0.3, 0.6) * w
        if cond == "outside_light":
            self.radius = rng.uniform(0.16, 0.26) * w
            cand = np.stack([rng.uniform(0, w, 24), rng.uniform(0, h, 24)], 1)
            dist = np.min(np.linalg.norm(cand[:, None, :] - self.points[None, :, :], axis=2), axis=1)
            lamp = cand[int(np.argmax(dist))]
        elif cond == "over_saturation" or rng.random() < 0.7:
            lamp = _point_along(self.points, rng.uniform(0.2, 0.8))[0] + rng.normal(0, 0.1 * w, 2)
        else:
            lamp = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h])
        self.lamp = lamp = np.asarray(lamp, np.float32)  # float64 anywhere would drag every field to float64
        aspect = rng.uniform(0.75, 1.3)
        d2 = ((low.x - lamp[0]) / (self.radius * aspect)) ** 2 + ((low.y - lamp[1]) / (self.radius / aspect)) ** 2
        self.cone = np.exp(-2.2 * d2) + rng.uniform(0.2, 0.7) * np.exp(-9.0 * d2) + rng.uniform(0.01, 0.04)

        # passage: walls near the frame edges, the cave going on into darkness somewhere
        vp = np.array([rng.uniform(0.15, 0.85) * w, rng.uniform(0.15, 0.85) * h], np.float32)
        sx = rng.uniform(0.12, 0.35) * w
        sy = sx * rng.uniform(0.5, 1.1)
        void = np.exp(-(((low.x - vp[0]) / sx) ** 2 + ((low.y - vp[1]) / sy) ** 2))
        d_near = rng.uniform(0.7, 1.3)
        depth = d_near * (0.8 + 0.5 * _value_noise(rng, self.lsize, 3)) + rng.uniform(3.0, 8.0) * void
        self.beta = np.asarray(self.st.water_attenuation_per_m, np.float32) * rng.uniform(0.8, 1.25, 3).astype(np.float32)
        self.gain = rng.uniform(1.0, 1.8)
        haze_strength = rng.uniform(0.02, 0.07)
        self.n_specks = int(rng.integers(10, 120) * (w * h) / (960 * 540)) + 2
        self.blur_sigma_px = rng.uniform(0.3, 1.0) * max(self.scale, 0.4)
        if cond == "over_saturation":
            self.gain *= rng.uniform(5.0, 9.0)
        elif cond == "scattering":
            haze_strength = rng.uniform(0.25, 0.45)
            self.beta = self.beta * 1.8
            self.n_specks *= 10
            self.blur_sigma_px *= 2.2
        elif cond == "low_contrast":
            self.gain *= rng.uniform(0.5, 0.8)

        # light goes out and back: 1/d^2 fall-off, and water absorbs red first
        self.wall_light = self._lit(depth)
        if cond == "low_contrast":  # the line lies on the wall, lit exactly like it
            self.line_light = self.wall_light
        else:  # the line hangs in the water in front of the walls, nearer at one end than the other
            line_len = float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())
            along = np.clip(((low.x - self.points[0, 0]) * self.axis[0] + (low.y - self.points[0, 1]) * self.axis[1])
                            / max(line_len, 1), 0, 1)
            d_a, d_b = d_near * rng.uniform(0.65, 1.1, 2)
            self.line_light = self._lit(d_a + (d_b - d_a) * along)
        if cond == "outside_light":  # the line in the dark, just visible as in the paper's Fig. 5d
            self.line_light = self.line_light + 0.004
        self.veil = (haze_strength * self.cone * (1 - np.exp(-0.3 * depth)))[..., None] * _linear(self.st.haze)

    def _lit(self, distance_m):
        d = distance_m[..., None]
        return (self.gain * self.cone)[..., None] / (d * d) * np.exp(-2.0 * d * self.beta)

    def rock(self):
        """Rock texture with relief shading: blotches, ledges, flowstone and speleothem bumps at
        coarse scales (quarter res), grain at fine scales (full res)."""
        rng, w, h, low, lsize, st = self.rng, self.w, self.h, self.low, self.lsize, self.st
        coarse = _fractal_noise(rng, lsize, (3, 7, 16, 40))
        ridges = 1.0 - np.abs(_value_noise(rng, lsize, rng.uniform(5, 12)) * 2 - 1)
        coarse += rng.uniform(0.3, 1.0) * ridges ** 4  # ledges and cracks
        if st.flowstone:  # vertical streaks where water ran down the wall, in patches
            streaks = cv2.resize(rng.random((3, max(4, int(lsize[0] / 2))), dtype=np.float32), lsize,
                                 interpolation=cv2.INTER_CUBIC)
            coarse += st.flowstone * 4.0 * streaks * _value_noise(rng, lsize, 3)
        crevices = coarse - cv2.GaussianBlur(coarse, (0, 0), 3)  # hollows collect no light
        spel, self.front_columns = _speleothems(rng, w, h, st, self.scale)
        spel_ys, spel_xs = _nonzero(spel)
        if len(spel_ys):  # rounded shapes: their blurred outline is a bump in the relief
            bump = cv2.resize(spel, lsize, interpolation=cv2.INTER_AREA).astype(np.float32) * (1 / 255)
            coarse += 2.5 * cv2.GaussianBlur(bump, (0, 0), 1.2)
        mix = np.clip(_value_noise(rng, lsize, rng.uniform(2, 6)) * 1.8 - 0.4, 0, 1)
        self.rock_light, self.rock_dark = _linear(st.rock_light), _linear(st.rock_dark)
        self.tint = rng.uniform(0.85, 1.15, 3).astype(np.float32)
        rock_colour = (self.rock_dark + (self.rock_light - self.rock_dark) * mix[..., None]) * self.tint
        rock_colour *= np.clip(1 + 0.6 * crevices, 0.3, 1.4)[..., None]

        grain_a = _value_noise(rng, (w, h), 110 * self.tex) - 0.5
        grain_b = _value_noise(rng, (w, h), 300 * self.tex) - 0.5
        self.detail = cv2.addWeighted(grain_b, 0.35, grain_a, -0.3, 0.85)  # albedo speckle

        # relief shading (at half resolution: it is smooth next to the albedo speckle): the lamp
        # sits beside the camera, so slopes facing it light up
        half = (max(8, w // 2), max(8, h // 2))
        relief = cv2.resize(coarse, half, interpolation=cv2.INTER_LINEAR)
        relief += 0.3 * cv2.resize(grain_a, half, interpolation=cv2.INTER_AREA)
        k = rng.uniform(2.0, 4.0) * self.tex * half[0] / w * 1.4
        gx = cv2.Sobel(relief, cv2.CV_32F, 1, 0, ksize=3, scale=k)
        gy = cv2.Sobel(relief, cv2.CV_32F, 0, 1, ksize=3, scale=k)
        ldx, ldy = (self.lamp[0] / w - 0.5) * 0.8, (self.lamp[1] / h - 0.5) * 0.8
        slope = cv2.magnitude(gx, gy)
        slope *= slope
        slope += 1
        shade = cv2.divide(cv2.addWeighted(gx, 0.5 * ldx, gy, 0.5 * ldy, 1.0), cv2.sqrt(slope))
        np.clip(shade, 0.05, 1.5, out=shade)
        shade = cv2.resize(shade, (w, h), interpolation=cv2.INTER_LINEAR)
        shade *= self.detail
        if len(spel_ys):  # speleothems: paler than the wall and nearer the lamp, so brighter
            rock_mean = float((self.rock_light + self.rock_dark).mean() / 2)
            boost = np.clip(1.6 * float(_linear(st.speleothem_colour).mean()) / rock_mean, 1.5, 2.5)
            shade[spel_ys, spel_xs] *= 1 + (boost - 1) * spel[spel_ys, spel_xs].astype(np.float32) * (1 / 255)
        self.shade = shade
        self.image = low.full(rock_colour * self.wall_light)
        cv2.multiply(self.image, cv2.merge([shade, shade, shade]), dst=self.image)

    def line_shadow(self):
        """The line's shadow on the wall (the lamp is off-axis). In 'shadow' frames it is dark and
        close, so it reads as a second line - but it is not caveline."""
        rng, w, h = self.rng, self.w, self.h
        strong = self.condition == "shadow"
        if not (strong or rng.random() < 0.3):
            return
        off = (rng.uniform(3, 7) if strong else rng.uniform(2, 5)) * self.width_px + 4 * self.scale
        self.shadow_offset = self.normal * off * (1 if rng.random() < 0.5 else -1)
        shadow = np.zeros((h, w), np.uint8)
        _draw_polyline(shadow, self.points + self.shadow_offset, self.width_px + (1 if strong else 2))
        blur_px = 0.5 + (0.3 if strong else 1.2) * self.width_px
        shadow = cv2.stackBlur(shadow, (2 * int(2 * blur_px) + 1,) * 2)  # Gaussian-like, cost independent of size
        strength = rng.uniform(0.75, 0.95) if strong else rng.uniform(0.2, 0.45)
        ys, xs = _nonzero(shadow)
        self.image[ys, xs] *= 1 - strength * (shadow[ys, xs].astype(np.float32)[:, None] * (1 / 255))

    def caveline(self):
        """The line: anti-aliased, lit by the lamp, a brighter core along its round top. The mask is
        the same polyline at the same thickness."""
        rng, w, h, st = self.rng, self.w, self.h, self.st
        colour = np.asarray(st.line_colours[int(rng.integers(len(st.line_colours)))], np.float32)
        colour = np.clip(colour * rng.uniform(*st.line_brightness) + rng.normal(0, 0.03, 3), 0, 1)
        if self.condition == "low_contrast":  # a line the colour of the rock around it
            rock = np.sqrt((self.rock_light + self.rock_dark) / 2) * self.tint
            colour = np.clip(rock * rng.uniform(1.05, 1.25), 0, 1)
            self.width_px = max(MIN_LINE_PX, int(round(rng.uniform(2, 5) * self.scale)))
        self.line_rgb = colour.astype(np.float32)
        coverage = np.zeros((h, w), np.uint8)
        _draw_polyline(coverage, self.points, self.width_px)
        ys, xs = _nonzero(coverage)
        glow = 0.8 + 0.3 * self.detail[ys, xs]
        if self.width_px >= 4:
            core = np.zeros((h, w), np.uint8)
            _draw_polyline(core, self.points, max(1, self.width_px // 3))
            glow *= 1 + 0.35 * core[ys, xs].astype(np.float32) * (1 / 255)
        _composite(self.image, ys, xs, coverage[ys, xs].astype(np.float32) * (1 / 255),
                   _linear(self.line_rgb) * self.low.at(self.line_light, ys, xs) * glow[:, None])
        self.mask = np.zeros((h, w), np.uint8)
        _draw_polyline(self.mask, self.points, self.width_px, value=1, antialias=False)

    def markers(self):
        """Arrows and cookies clipped onto the line: in front of it, never caveline."""
        rng, w, h, scale = self.rng, self.w, self.h, self.scale
        coverage = np.zeros((h, w), np.uint8)
        premultiplied = np.zeros((h, w, 3), np.uint8)  # colour x coverage, so overlaps stay right
        blocked = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.choice([0, 0, 1, 1, 1, 2, 3]))):
            p, d = _point_along(self.points, rng.uniform(0.1, 0.9))
            if rng.random() < 0.5:
                d = -d
            kind = "arrow" if rng.random() < 0.6 else "cookie"
            colour = tuple(int(v * 255) for v in MARKER_COLOURS[int(rng.integers(len(MARKER_COLOURS)))])
            if kind == "arrow":
                size_px = max(6.0, rng.uniform(24, 40) * scale + 2 * self.width_px)
                poly = _arrow_polygon(p + d * size_px * 0.5, d, size_px, size_px * rng.uniform(0.35, 0.5))
                _fill_polygon(coverage, poly)
                _fill_polygon(premultiplied, poly, colour)
                _fill_polygon(blocked, poly, 1, antialias=False)
            else:
                r = max(3.0, rng.uniform(9, 16) * scale + self.width_px)
                centre = tuple(int(v) for v in np.round(p * _AA_ONE))
                cv2.circle(coverage, centre, int(r * _AA_ONE), 255, -1, cv2.LINE_AA, _AA_SHIFT)
                cv2.circle(premultiplied, centre, int(r * _AA_ONE), colour, -1, cv2.LINE_AA, _AA_SHIFT)
                cv2.circle(blocked, centre, int(r * _AA_ONE), 1, -1, cv2.LINE_8, _AA_SHIFT)
                size_px = 2 * r
            self.markers_meta.append({"kind": kind, "x": round(float(p[0]), 1), "y": round(float(p[1]), 1),
                                      "size_px": round(float(size_px), 1),
                                      "angle_deg": round(math.degrees(math.atan2(d[1], d[0])), 1)})
        if self.markers_meta:
            ys, xs = _nonzero(coverage)
            a = coverage[ys, xs].astype(np.float32)
            albedo = _linear(np.clip(premultiplied[ys, xs] / np.maximum(a, 1)[:, None], 0, 1))
            lit = self.low.at(self.line_light, ys, xs) * (0.8 + 0.3 * self.detail[ys, xs, None])
            _composite(self.image, ys, xs, a * (1 / 255), albedo * lit)
            self.mask[blocked > 0] = 0

    def occluders(self):
        """Rock (or a column) in front of the line hides part of it; the mask loses that part."""
        rng, w, h, low = self.rng, self.w, self.h, self.low
        shapes = list(self.front_columns)
        if rng.random() < 0.25:
            p = _point_along(self.points, rng.uniform(0.15, 0.85))[0]
            radius = rng.uniform(0.06, 0.16) * w
            shapes.append(_rock_blob(rng, p + self.normal * rng.uniform(-0.6, 0.6) * radius, radius))
        if not shapes:
            return
        coverage = np.zeros((h, w), np.uint8)
        for poly in shapes:
            _fill_polygon(coverage, poly)
        coverage = cv2.GaussianBlur(coverage, (0, 0), 0.8 + 1.5 * self.scale)  # near the camera: out of focus
        hidden = (coverage >= 128) & (self.mask > 0)
        visible_before = int(self.mask.sum())
        if int(hidden.sum()) > 0.6 * visible_before:  # keep every frame a caveline frame
            return
        self.mask[hidden] = 0
        self.occluded = bool(hidden.any())
        ys, xs = _nonzero(coverage)
        near_m = rng.uniform(0.4, 0.9)
        lit = (self.gain * rng.uniform(0.05, 0.35) / (near_m * near_m)) * np.exp(-2 * near_m * self.beta)
        # round it off: darker towards its outline, like a boulder lit from the front
        dome = cv2.GaussianBlur(cv2.resize(coverage, self.lsize, interpolation=cv2.INTER_AREA).astype(np.float32),
                                (0, 0), 0.02 * low.lw) * (1 / 255)
        light = low.at(self.cone, ys, xs, nearest=True) * np.sqrt(low.at(dome, ys, xs, nearest=True))
        face = _linear(self.st.speleothem_colour) * lit * self.shade[h - 1 - ys, w - 1 - xs, None]  # wall texture, flipped
        _composite(self.image, ys, xs, coverage[ys, xs].astype(np.float32) * (1 / 255), face * light[:, None])

    def backscatter(self):
        """Haze in front of everything, specks and out-of-focus flakes lit by the lamp."""
        rng, w, h, n = self.rng, self.w, self.h, self.n_specks
        self.image += self.low.full(self.veil)
        py, px = rng.integers(0, h, n), rng.integers(0, w, n)
        brightness = rng.uniform(0.05, 0.6, n).astype(np.float32) * self.low.at(self.cone, py, px) * self.gain
        _add_specks(self.image, py, px, brightness, sigma_px=0.7 + 0.8 * self.scale)
        flakes = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(0, 30 if self.condition == "scattering" else 6))):
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.circle(flakes, c, max(1, int(rng.uniform(3, 14) * self.scale)), int(rng.integers(20, 90)), -1,
                       cv2.LINE_AA)
        ys, xs = _nonzero(flakes)
        self.image[ys, xs] += (flakes[ys, xs].astype(np.float32) * (0.0006 * self.gain))[:, None] * _SPECK_RGB

    def camera(self):
        """Defocus, motion blur now and then, tone curve, sensor noise, JPEG. Returns (JPEG bytes,
        the decoded RGB uint8 image)."""
        rng, w, h = self.rng, self.w, self.h
        image = cv2.GaussianBlur(self.image, (0, 0), self.blur_sigma_px)
        if rng.random() < 0.12:
            klen = max(3, int(rng.uniform(3, 9) * self.scale) | 1)
            kernel = np.zeros((klen, klen), np.float32)
            kernel[klen // 2, :] = 1.0
            rot = cv2.getRotationMatrix2D(((klen - 1) / 2, (klen - 1) / 2), rng.uniform(0, 180), 1.0)
            kernel = cv2.warpAffine(kernel, rot, (klen, klen))
            image = cv2.filter2D(image, -1, kernel / max(float(kernel.sum()), 1e-6))
        np.clip(image, 0.0, 1.0, out=image)
        image = cv2.sqrt(image)
        oy = int(rng.integers(0, 257))  # whole rows: a contiguous slice of the bank, no copy
        image = cv2.scaleAdd(_noise_bank(w, h)[oy:oy + h], float(rng.uniform(0.008, 0.03)), image)
        bgr = cv2.cvtColor(cv2.convertScaleAbs(image, alpha=255.0), cv2.COLOR_RGB2BGR)  # |.|: noise below black folds up
        self.jpeg_quality = int(rng.integers(55, 93))
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:  # pragma: no cover - OpenCV always encodes a valid array
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes(), cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def meta(self) -> dict:
        return {
            "style": self.site,
            "condition": self.condition,
            "points": [[round(float(x), 1), round(float(y), 1)] for x, y in self.points],
            "width_px": int(self.width_px),
            "markers": self.markers_meta,
            "occluded": bool(self.occluded),
            "line_rgb": [int(round(float(v) * 255)) for v in self.line_rgb],
            "lamp": {"x": round(float(self.lamp[0]), 1), "y": round(float(self.lamp[1]), 1),
                     "radius_px": round(float(self.radius), 1)},
            "shadow_offset_px": None if self.shadow_offset is None else [round(float(v), 1) for v in self.shadow_offset],
            "jpeg_quality": self.jpeg_quality,
        }


# --------------------------------------------------------------------------------------------
# Dataset on disk
# --------------------------------------------------------------------------------------------

def parse_sites(sites) -> list[str]:
    """'florida,mexico' or a list -> checked, de-duplicated site names in the order given."""
    if isinstance(sites, str):
        sites = [s.strip() for s in sites.split(",")]
    names = []
    for s in sites:
        if not s:
            continue
        if s == CHALLENGE_SITE:
            raise ClvitError(f"site {s!r}: the challenge set is asked for with --challenge N (challenge=N)")
        if s not in SITES:
            raise ClvitError(f"site {s!r}: unknown (known: {', '.join(SITES)})")
        if s not in names:
            names.append(s)
    return names


def write_dataset(out, sites=SITES, per_site: int = 100, challenge: int = 0, size=(960, 540), seed: int = 0,
                  preview: bool = False, progress: bool = True) -> dict:
    """Render `per_site` frames for each site (and `challenge` CL-Challenge frames) into

        OUT/<site>/images/<site>_<index>.jpg   the frame (the camera's own JPEG, stored as is)
        OUT/<site>/masks/<site>_<index>.png    0 background, 255 caveline
        OUT/<site>/lines.jsonl                 one JSON object per frame (README, 'clvit synth')

    plus OUT/preview.png (a contact sheet) with `preview`. Returns a summary dict (the CLI's --json).
    Frames listed in an earlier lines.jsonl but not rendered now are removed, so images, masks and
    lines.jsonl always agree.
    """
    from ..progress import progress_bar

    out = Path(out)
    names = parse_sites(sites)
    w, h = _check_size(size)
    for value, what in ((per_site, "per_site"), (challenge, "challenge"), (seed, "seed")):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
            raise ClvitError(f"{what} {value!r}: expected a whole number")
    if names and per_site < 1:
        raise ClvitError(f"per-site count {per_site}: must be at least 1")
    if challenge < 0:
        raise ClvitError(f"challenge count {challenge}: must be 0 or more")
    if seed < 0:
        raise ClvitError(f"seed {seed}: must be 0 or more")
    if not names and challenge == 0:
        raise ClvitError("nothing to render: give at least one site or a challenge count")
    if out.exists() and not out.is_dir():
        raise ClvitError(f"{out}: exists and is not a folder")
    plan = [(s, per_site) for s in names] + ([(CHALLENGE_SITE, challenge)] if challenge else [])
    for site, _ in plan:
        for sub in ("", "images", "masks"):
            folder = out / site / sub
            if folder.exists() and not folder.is_dir():
                raise ClvitError(f"{folder}: exists and is not a folder")

    started = time.perf_counter()
    samples: dict[str, list] = {}
    total = sum(n for _, n in plan)
    with progress_bar(total=total, desc="synth", unit="frame", enabled=progress) as bar:
        for site, count in plan:
            site_dir = out / site
            stale = set(_listed_names(site_dir / "lines.jsonl"))
            lines = []
            for index in range(count):
                condition = CHALLENGE_CONDITIONS[index % len(CHALLENGE_CONDITIONS)] if site == CHALLENGE_SITE else None
                jpeg, image, mask, meta = _render(site, frame_rng(seed, site, index), (w, h), condition)
                name = f"{site}_{index:05d}"
                write_bytes(site_dir / "images" / f"{name}.jpg", jpeg)
                write_image(site_dir / "masks" / f"{name}.png", mask * np.uint8(255))
                lines.append(json.dumps({"name": name, "image": f"images/{name}.jpg", "mask": f"masks/{name}.png",
                                         "site": site, **meta}, separators=(",", ":")))
                stale.discard(name)
                if preview and index < PREVIEW_FRAMES_PER_SITE:
                    samples.setdefault(site, []).append((image, mask, meta["condition"] or name))
                bar.update(1)
            write_text(site_dir / "lines.jsonl", "\n".join(lines) + "\n")
            for name in sorted(stale):  # frames of an earlier, larger run
                for path in (site_dir / "images" / f"{name}.jpg", site_dir / "masks" / f"{name}.png"):
                    path.unlink(missing_ok=True)
    seconds = time.perf_counter() - started
    preview_path = None
    if preview:
        preview_path = out / "preview.png"
        write_image(preview_path, contact_sheet([(site, samples[site]) for site, _ in plan]))
    return {
        "out": str(out),
        "sites": [site for site, _ in plan],
        "counts": {site: n for site, n in plan},
        "frames": total,
        "size": [w, h],
        "seed": int(seed),
        "seconds": round(seconds, 3),
        "frames_per_second": round(total / seconds, 2) if seconds > 0 else None,
        "preview": None if preview_path is None else str(preview_path),
    }


def _check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ClvitError(f"size {size!r}: expected (width, height)") from None
    if not (16 <= w <= MAX_SIDE_PX and 16 <= h <= MAX_SIDE_PX):
        raise ClvitError(f"size {w}x{h}: width and height must be between 16 and {MAX_SIDE_PX} px")
    return w, h


def _listed_names(path: Path) -> list[str]:
    """Frame names in an existing lines.jsonl (none if it is missing or unreadable)."""
    try:
        text = path.read_text()
    except OSError:
        return []
    names = []
    for line in text.splitlines():
        try:
            name = json.loads(line).get("name")
        except (ValueError, AttributeError):
            continue
        if isinstance(name, str) and "/" not in name and "\\" not in name and not name.startswith("."):
            names.append(name)
    return names


def contact_sheet(rows, panel_width: int = 320) -> np.ndarray:
    """One row per site: each frame beside a copy with its mask tinted, the site name on the left.

    `rows` is [(label, [(image RGB, mask {0,1}, caption), ...]), ...]; returns an RGB uint8 image.
    """
    label_w, gap, caption_h = 110, 6, 18
    first = next(frames[0] for _, frames in rows if frames)
    ph = max(16, int(round(panel_width * first[0].shape[0] / first[0].shape[1])))
    cols = max(len(frames) for _, frames in rows)
    sheet_w = label_w + cols * (2 * panel_width + gap) + gap
    sheet_h = len(rows) * (ph + caption_h + gap) + gap
    sheet = np.full((sheet_h, sheet_w, 3), 24, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for r, (label, frames) in enumerate(rows):
        top = gap + r * (ph + caption_h + gap)
        cv2.putText(sheet, label, (8, top + caption_h + ph // 2), font, 0.6, (235, 235, 235), 1, cv2.LINE_AA)
        for c, (image, mask, caption) in enumerate(frames):
            left = label_w + c * (2 * panel_width + gap)
            small = cv2.resize(image, (panel_width, ph), interpolation=cv2.INTER_AREA)
            # area-shrunk mask, any coverage kept: a 2 px line must stay visible in the sheet
            small_mask = cv2.resize(mask.astype(np.float32), (panel_width, ph), interpolation=cv2.INTER_AREA) > 0.05
            tinted = small.copy()
            tinted[small_mask] = (0.35 * tinted[small_mask] + 0.65 * np.array([255, 40, 200])).astype(np.uint8)
            y = top + caption_h
            sheet[y:y + ph, left:left + panel_width] = small
            sheet[y:y + ph, left + panel_width:left + 2 * panel_width] = tinted
            cv2.putText(sheet, str(caption), (left + 2, top + caption_h - 5), font, 0.45, (200, 200, 200), 1,
                        cv2.LINE_AA)
    return sheet
