"""The scene: rock texture with relief shading, speleothems (stalactites, stalagmites, columns),
flowstone, a sediment floor, and rock or silt in front of the line.

The scene type (rock, sediment, clay, flowstone, speleothems, restriction, open water; see
`presets.SCENES`) sets the palette, texture and passage shape; the site styles set them directly.
"""

from __future__ import annotations

import cv2
import numpy as np

from .geometry import (
    composite,
    fill_polygon,
    fractal_noise,
    linear,
    nonzero,
    point_along,
    rock_blob,
    value_noise,
)
from .presets import SCENES, SiteStyle

_SEDIMENT_RGB = (0.62, 0.56, 0.44)


def speleothems(rng, w, h, style: SiteStyle, scale):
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
        xs = x + rng.uniform(-0.4, 0.4) * half * ts**2
        poly = np.concatenate([np.stack([xs - widths, ys], 1), np.stack([xs + widths, ys], 1)[::-1]])
        fill_polygon(layer, poly)
    for _ in range(int(rng.integers(style.columns[0], style.columns[1] + 1))):
        x = rng.uniform(0.05, 0.95) * w
        waist = rng.uniform(8, 36) * scale + 1
        ys = np.linspace(-0.05 * h, 1.05 * h, 11)
        u = np.abs(np.linspace(-1, 1, 11))
        widths = waist * (1 + 1.8 * u**2) * rng.uniform(0.85, 1.15, 11)
        xs = x + np.cumsum(rng.normal(0, 0.12 * waist, 11))
        poly = np.concatenate([np.stack([xs - widths, ys], 1), np.stack([xs + widths, ys], 1)[::-1]])
        if rng.random() < 0.35:
            front.append(poly.astype(np.float32))
        else:
            fill_polygon(layer, poly)
    return layer, front


def rock(f):
    """Rock texture with relief shading: blotches, ledges, flowstone and speleothem bumps at
    coarse scales (quarter res), grain at fine scales (full res)."""
    rng, w, h, low, lsize, st = f.rng, f.w, f.h, f.low, f.lsize, f.st
    coarse = fractal_noise(rng, lsize, (3, 7, 16, 40))
    ridges = 1.0 - np.abs(value_noise(rng, lsize, rng.uniform(5, 12)) * 2 - 1)
    coarse += rng.uniform(0.3, 1.0) * ridges**4  # ledges and cracks
    if st.flowstone:  # vertical streaks where water ran down the wall, in patches
        streaks = cv2.resize(
            rng.random((3, max(4, int(lsize[0] / 2))), dtype=np.float32), lsize, interpolation=cv2.INTER_CUBIC
        )
        coarse += st.flowstone * 4.0 * streaks * value_noise(rng, lsize, 3)
    crevices = coarse - cv2.GaussianBlur(coarse, (0, 0), 3)  # hollows collect no light
    spel, f.front_columns = speleothems(rng, w, h, st, f.scale)
    spel_ys, spel_xs = nonzero(spel)
    if len(spel_ys):  # rounded shapes: their blurred outline is a bump in the relief
        bump = cv2.resize(spel, lsize, interpolation=cv2.INTER_AREA).astype(np.float32) * (1 / 255)
        coarse += 2.5 * cv2.GaussianBlur(bump, (0, 0), 1.2)
    mix = np.clip(value_noise(rng, lsize, rng.uniform(2, 6)) * 1.8 - 0.4, 0, 1)
    f.rock_light, f.rock_dark = linear(st.rock_light), linear(st.rock_dark)
    f.tint = rng.uniform(0.85, 1.15, 3).astype(np.float32)
    rock_colour = (f.rock_dark + (f.rock_light - f.rock_dark) * mix[..., None]) * f.tint
    rock_colour *= np.clip(1 + 0.6 * crevices, 0.3, 1.4)[..., None]
    if f.horizon_y is not None:  # sediment floor: paler, smooth, rippled where the current ran
        floor = np.clip((low.y - f.horizon_y) / (0.05 * h), 0, 1)[..., None]
        ripples = 0.85 + 0.15 * np.sin(
            low.y * (rng.uniform(0.15, 0.4) / max(f.scale, 0.25)) + 3 * value_noise(rng, lsize, 4)
        )
        rock_colour += floor * (linear(_SEDIMENT_RGB) * f.tint * ripples[..., None] - rock_colour)

    grain_a = value_noise(rng, (w, h), 110 * f.tex) - 0.5
    grain_b = value_noise(rng, (w, h), 300 * f.tex) - 0.5
    grain = 1.0 if f.look is None else SCENES[f.look.scene].grain  # clay and silt are smooth
    f.detail = cv2.addWeighted(grain_b, 0.35 * grain, grain_a, -0.3 * grain, 0.85)  # albedo speckle

    # relief shading (at half resolution: it is smooth next to the albedo speckle): the lamp
    # sits beside the camera, so slopes facing it light up
    half = (max(8, w // 2), max(8, h // 2))
    relief = cv2.resize(coarse, half, interpolation=cv2.INTER_LINEAR)
    relief += 0.3 * cv2.resize(grain_a, half, interpolation=cv2.INTER_AREA)
    k = rng.uniform(2.0, 4.0) * f.tex * half[0] / w * 1.4
    gx = cv2.Sobel(relief, cv2.CV_32F, 1, 0, ksize=3, scale=k)
    gy = cv2.Sobel(relief, cv2.CV_32F, 0, 1, ksize=3, scale=k)
    ldx, ldy = (f.lamp[0] / w - 0.5) * 0.8, (f.lamp[1] / h - 0.5) * 0.8
    slope = cv2.magnitude(gx, gy)
    slope *= slope
    slope += 1
    shade = cv2.divide(cv2.addWeighted(gx, 0.5 * ldx, gy, 0.5 * ldy, 1.0), cv2.sqrt(slope))
    np.clip(shade, 0.05, 1.5, out=shade)
    shade = cv2.resize(shade, (w, h), interpolation=cv2.INTER_LINEAR)
    shade *= f.detail
    if len(spel_ys):  # speleothems: paler than the wall and nearer the lamp, so brighter
        rock_mean = float((f.rock_light + f.rock_dark).mean() / 2)
        boost = np.clip(1.6 * float(linear(st.speleothem_colour).mean()) / rock_mean, 1.5, 2.5)
        shade[spel_ys, spel_xs] *= 1 + (boost - 1) * spel[spel_ys, spel_xs].astype(np.float32) * (1 / 255)
    f.shade = shade
    f.image = low.full(rock_colour * f.wall_light)
    cv2.multiply(f.image, cv2.merge([shade, shade, shade]), dst=f.image)


def occluders(f):
    """Rock (or a column) in front of the line hides part of it; the mask loses that part."""
    if f.look is not None and f.look.silt_cloud:
        silt_cloud(f)
    rng, w, h, low = f.rng, f.w, f.h, f.low
    shapes = list(f.front_columns)
    if rng.random() < 0.25:
        p = point_along(f.points, rng.uniform(0.15, 0.85))[0]
        radius = rng.uniform(0.06, 0.16) * w
        shapes.append(rock_blob(rng, p + f.normal * rng.uniform(-0.6, 0.6) * radius, radius))
    if not shapes:
        return
    coverage = np.zeros((h, w), np.uint8)
    for poly in shapes:
        fill_polygon(coverage, poly)
    coverage = cv2.GaussianBlur(coverage, (0, 0), 0.8 + 1.5 * f.scale)  # near the camera: out of focus
    hidden = (coverage >= 128) & (f.mask > 0)
    visible_before = int(f.mask.sum())
    if int(hidden.sum()) > 0.6 * visible_before:  # keep every frame a caveline frame
        return
    f.mask[hidden] = 0
    f.occluded = bool(hidden.any())
    ys, xs = nonzero(coverage)
    near_m = rng.uniform(0.4, 0.9)
    lit = (f.gain * rng.uniform(0.05, 0.35) / (near_m * near_m)) * np.exp(-2 * near_m * f.beta)
    # round it off: darker towards its outline, like a boulder lit from the front
    dome = cv2.GaussianBlur(
        cv2.resize(coverage, f.lsize, interpolation=cv2.INTER_AREA).astype(np.float32), (0, 0), 0.02 * low.lw
    ) * (1 / 255)
    light = low.at(f.cone, ys, xs, nearest=True) * np.sqrt(low.at(dome, ys, xs, nearest=True))
    face = linear(f.st.speleothem_colour) * lit * f.shade[h - 1 - ys, w - 1 - xs, None]  # wall texture, flipped
    composite(f.image, ys, xs, coverage[ys, xs].astype(np.float32) * (1 / 255), face * light[:, None])


def silt_cloud(f):
    """A cloud of stirred-up silt drifting across the line: where it is dense the line is gone."""
    rng, w, low = f.rng, f.w, f.low
    centre = point_along(f.points, rng.uniform(0.2, 0.8))[0]
    radius = rng.uniform(0.08, 0.25) * w
    blob = np.zeros(f.lsize[::-1], np.float32)
    fill_polygon(blob, rock_blob(rng, centre * (low.lw / w), radius * low.lw / w), 1.0, antialias=False)
    density = cv2.GaussianBlur(blob, (0, 0), max(1.0, 0.25 * radius * low.lw / w))
    density *= 0.6 + 0.8 * value_noise(rng, f.lsize, 6)
    density = np.clip(density * rng.uniform(0.9, 1.4), 0, 1)
    opacity = cv2.convertScaleAbs(low.full(density), alpha=255.0)
    hidden = (opacity > 191) & (f.mask > 0)
    if int(hidden.sum()) > 0.6 * int(f.mask.sum()):
        return
    f.mask[hidden] = 0
    f.occluded = f.occluded or bool(hidden.any())
    ys, xs = nonzero(opacity)
    silt = linear(f.st.haze) * 1.5 + linear(_SEDIMENT_RGB) * 0.5
    glow = np.clip(low.at(f.cone, ys, xs, nearest=True) * (f.gain * 0.25), 0, 1.5)
    composite(f.image, ys, xs, opacity[ys, xs] * np.float32(1 / 255), glow[:, None] * silt)
