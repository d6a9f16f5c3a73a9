"""The water and the light: lamp cones with fall-off and hot spots, darkness beyond them, the
passage's distance map, colour cast and turbidity, haze, backscatter and marine snow.

Light goes out from the lamp and back to the camera: it falls off as 1 / d ** p (p = 2 for a point
source) and the water absorbs it per metre, red first in clear water, blue first in tannic water.
All fields here are smooth, so they live on the quarter-resolution grid (`LowRes`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .geometry import linear, nonzero, point_along, value_noise
from .presets import SCENES


def lamp_and_water(f):
    """Lamp cone (mostly pointed near the line: the pilot follows it), the passage's distance
    map, and from them how much lamp light comes back from the walls and from the line."""
    rng, w, h, low, cond, look = f.rng, f.w, f.h, f.low, f.condition, f.look
    f.radius = rng.uniform(0.3, 0.6) * w
    if cond == "outside_light":
        f.radius = rng.uniform(0.16, 0.26) * w
        cand = np.stack([rng.uniform(0, w, 24), rng.uniform(0, h, 24)], 1)
        dist = np.min(np.linalg.norm(cand[:, None, :] - f.points[None, :, :], axis=2), axis=1)
        lamp = cand[int(np.argmax(dist))]
    elif cond == "over_saturation" or rng.random() < (0.7 if look is None else 0.9):  # broad: fewer lines in the dark
        lamp = point_along(f.points, rng.uniform(0.2, 0.8))[0] + rng.normal(0, 0.1 * w, 2)
    else:
        lamp = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h])
    f.lamp = lamp = np.asarray(lamp, np.float32)  # float64 anywhere would drag every field to float64
    aspect = rng.uniform(0.75, 1.3)
    hot_spot, ambient = rng.uniform(0.2, 0.7), rng.uniform(0.01, 0.04)
    if look is not None:
        hot_spot, ambient = look.hot_spot, look.ambient
    f.cone = _cone(low, lamp, f.radius, aspect, hot_spot) + ambient
    if look is not None and look.lights == 2:  # a second lamp: two hot spots, two shadows
        second = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h], np.float32)
        f.cone += rng.uniform(0.4, 1.0) * _cone(
            low, second, rng.uniform(0.2, 0.5) * w, rng.uniform(0.75, 1.3), hot_spot * rng.uniform(0.5, 1.5)
        )

    # passage: walls near the frame edges, the cave going on into darkness somewhere
    scene = SCENES[look.scene] if look is not None else None
    vp = np.array([rng.uniform(0.15, 0.85) * w, rng.uniform(0.15, 0.85) * h], np.float32)
    sx = rng.uniform(*(scene.void_size if scene else (0.12, 0.35))) * w
    sy = sx * rng.uniform(0.5, 1.1)
    void = np.exp(-(((low.x - vp[0]) / sx) ** 2 + ((low.y - vp[1]) / sy) ** 2))
    d_near = rng.uniform(0.7, 1.3)
    depth = (
        d_near * (0.8 + 0.5 * value_noise(rng, f.lsize, 3))
        + rng.uniform(*(scene.void_depth_m if scene else (3.0, 8.0))) * void
    )
    if scene is not None and scene.floor:  # a sediment floor: nearer towards the bottom of the frame
        f.horizon_y = float(rng.uniform(0.25, 0.6) * h)
        below = np.clip((low.y - f.horizon_y) / max(h - f.horizon_y, 1), 1e-3, 1)
        depth = np.where(low.y > f.horizon_y, np.minimum(depth, d_near / below), depth).astype(np.float32)
    f.beta = np.asarray(f.st.water_attenuation_per_m, np.float32) * rng.uniform(0.8, 1.25, 3).astype(np.float32)
    f.gain = rng.uniform(1.0, 1.8)
    haze_strength = rng.uniform(0.02, 0.07)
    f.n_specks = int(rng.integers(10, 120) * (w * h) / (960 * 540)) + 2
    f.blur_sigma_px = rng.uniform(0.3, 1.0) * max(f.scale, 0.4)
    if cond == "over_saturation":
        f.gain *= rng.uniform(5.0, 9.0)
    elif cond == "scattering":
        haze_strength = rng.uniform(0.25, 0.45)
        f.beta = f.beta * 1.8
        f.n_specks *= 10
        f.blur_sigma_px *= 2.2
    elif cond == "low_contrast":
        f.gain *= rng.uniform(0.5, 0.8)
    if look is not None:  # turbidity: silt in the water scatters the lamp back and blurs the view
        t = look.turbidity
        f.beta = np.asarray(look.attenuation_per_m, np.float32) * (1 + 1.5 * t)
        haze_strength = 0.02 + 0.5 * t
        f.n_specks = int(f.n_specks * (1 + 6 * t))
        f.blur_sigma_px = look.defocus_sigma_px * (1 + 1.5 * t)
        f.falloff_exponent = look.falloff_exponent

    # light goes out and back: 1/d^p fall-off, and water absorbs red first
    f.wall_light = lit(f, depth)
    if cond == "low_contrast":  # the line lies on the wall, lit exactly like it
        f.line_light = f.wall_light
    else:  # the line hangs in the water in front of the walls, nearer at one end than the other
        line_len = float(np.linalg.norm(np.diff(f.points, axis=0), axis=1).sum())
        along = np.clip(
            ((low.x - f.points[0, 0]) * f.axis[0] + (low.y - f.points[0, 1]) * f.axis[1]) / max(line_len, 1), 0, 1
        )
        d_a, d_b = d_near * rng.uniform(0.65, 1.1, 2)
        f.line_light = lit(f, d_a + (d_b - d_a) * along)
    if cond == "outside_light":  # the line in the dark, just visible as in the paper's Fig. 5d
        f.line_light = f.line_light + 0.004
    f.veil = (haze_strength * f.cone * (1 - np.exp(-0.3 * depth)))[..., None] * linear(f.st.haze)


def _cone(low, centre, radius_px, aspect, hot_spot):
    d2 = ((low.x - centre[0]) / (radius_px * aspect)) ** 2 + ((low.y - centre[1]) / (radius_px / aspect)) ** 2
    return np.exp(-2.2 * d2) + hot_spot * np.exp(-9.0 * d2)


def lit(f, distance_m):
    """Lamp light that comes back from a surface `distance_m` away (per pixel of the low grid)."""
    d = distance_m[..., None]
    falloff = d * d if f.falloff_exponent == 2.0 else d**f.falloff_exponent
    return (f.gain * f.cone)[..., None] / falloff * np.exp(-2.0 * d * f.beta)


_SPECK_RGB = linear((0.85, 0.92, 0.95))


def _add_specks(image, ys, xs, brightness, sigma_px):
    """Add small Gaussian dots (backscatter) at (ys, xs) without touching the rest of the frame."""
    r = max(1, int(math.ceil(2 * sigma_px)))
    oy, ox = np.mgrid[-r : r + 1, -r : r + 1]
    weights = np.exp(-(oy * oy + ox * ox) / (2 * sigma_px * sigma_px)).astype(np.float32).ravel()
    h, w = image.shape[:2]
    yy = np.clip(ys[:, None] + oy.ravel()[None, :], 0, h - 1).ravel()
    xx = np.clip(xs[:, None] + ox.ravel()[None, :], 0, w - 1).ravel()
    values = (brightness[:, None] * weights[None, :]).ravel()[:, None] * _SPECK_RGB
    np.add.at(image, (yy, xx), values)


def backscatter(f):
    """Haze in front of everything, specks (marine snow) and out-of-focus flakes lit by the lamp."""
    rng, w, h, n = f.rng, f.w, f.h, f.n_specks
    f.image += f.low.full(f.veil)
    py, px = rng.integers(0, h, n), rng.integers(0, w, n)
    brightness = rng.uniform(0.05, 0.6, n).astype(np.float32) * f.low.at(f.cone, py, px) * f.gain
    _add_specks(f.image, py, px, brightness, sigma_px=0.7 + 0.8 * f.scale)
    flakes = np.zeros((h, w), np.uint8)
    many = f.condition == "scattering" or (f.look is not None and f.look.turbidity > 0.4)
    for _ in range(int(rng.integers(0, 30 if many else 6))):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(flakes, c, max(1, int(rng.uniform(3, 14) * f.scale)), int(rng.integers(20, 90)), -1, cv2.LINE_AA)
    ys, xs = nonzero(flakes)
    f.image[ys, xs] += (flakes[ys, xs].astype(np.float32) * (0.0006 * f.gain))[:, None] * _SPECK_RGB
