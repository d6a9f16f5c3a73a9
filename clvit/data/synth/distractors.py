"""Things in the water that are not caveline: divers (with fins and bubbles), bubble clouds, hoses
(long, thin and line-like: the hardest negatives) and other robots with their own lamps. They stand
in front of the line, so the mask loses what they hide.
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import (
    composite,
    draw_polyline,
    ellipse_polygon,
    fill_circle,
    fill_polygon,
    linear,
    nonzero,
)

_SUIT_SRGB = ((0.06, 0.06, 0.07), (0.10, 0.12, 0.20), (0.25, 0.22, 0.18))
_KIT_SRGB = ((0.95, 0.80, 0.10), (0.90, 0.35, 0.08), (0.20, 0.30, 0.80), (0.6, 0.6, 0.62))


def distractors(f):
    """Draw the look's distractors; each is a flat-coloured shape lit by the lamp at 1-3 m."""
    if f.look is None or not f.look.distractors:
        return
    rng, w, h = f.rng, f.w, f.h
    coverage = np.zeros((h, w), np.uint8)
    premultiplied = np.zeros((h, w, 3), np.uint8)
    lamps = []
    for kind in f.look.distractors:
        if kind == "diver":
            _diver(rng, f, coverage, premultiplied)
        elif kind == "hose":
            _hose(rng, f, coverage, premultiplied)
        elif kind == "robot":
            lamps += _robot(rng, f, coverage, premultiplied)
        elif kind == "bubbles":
            centre = np.array([rng.uniform(0, w), rng.uniform(0, h)])
            _bubbles(rng, f, centre, int(rng.integers(8, 40)))
    ys, xs = nonzero(coverage)
    if len(ys):
        a = coverage[ys, xs].astype(np.float32)
        albedo = linear(np.clip(premultiplied[ys, xs] / np.maximum(a, 1)[:, None], 0, 1))
        near_m = rng.uniform(1.0, 3.0)
        light = (f.low.at(f.cone, ys, xs, nearest=True) * (f.gain / near_m**2))[:, None] * np.exp(-2 * near_m * f.beta)
        composite(f.image, ys, xs, a * (1 / 255), albedo * light * (0.8 + 0.3 * f.detail[ys, xs, None]))
        hidden = (coverage >= 128) & (f.mask > 0)
        if int(hidden.sum()) <= 0.6 * int(f.mask.sum()):  # keep every frame a caveline frame
            f.mask[hidden] = 0
            f.occluded = f.occluded or bool(hidden.any())
    for centre, radius in lamps:  # a robot's own lamps: hot spots that blind the camera
        glow = np.zeros((h, w), np.uint8)
        fill_circle(glow, centre, radius * 3, 60)
        fill_circle(glow, centre, radius, 255)
        gy, gx = nonzero(glow)
        f.image[gy, gx] += (glow[gy, gx].astype(np.float32) * (3.0 / 255))[:, None] * linear((1.0, 0.97, 0.9))


def _paint(coverage, premultiplied, poly, srgb):
    fill_polygon(coverage, poly)
    fill_polygon(premultiplied, poly, tuple(int(v * 255) for v in srgb))


def _diver(rng, f, coverage, premultiplied):
    w, h, s = f.w, f.h, f.scale
    centre = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h])
    angle = rng.uniform(0, 2 * math.pi)
    length = rng.uniform(180, 420) * s
    axis = np.array([math.cos(angle), math.sin(angle)])
    suit = _SUIT_SRGB[int(rng.integers(len(_SUIT_SRGB)))]
    kit = _KIT_SRGB[int(rng.integers(len(_KIT_SRGB)))]
    _paint(coverage, premultiplied, ellipse_polygon(centre, (length * 0.32, length * 0.11), angle), suit)
    _paint(
        coverage,
        premultiplied,
        ellipse_polygon(centre - axis * length * 0.05, (length * 0.2, length * 0.06), angle),
        kit,
    )  # tank
    head = centre + axis * length * 0.38
    _paint(coverage, premultiplied, ellipse_polygon(head, (length * 0.08, length * 0.07), angle), suit)
    normal = np.array([-axis[1], axis[0]])
    for side in (-1, 1):  # legs and fins
        hip = centre - axis * length * 0.28 + normal * side * length * 0.05
        foot = hip - axis * length * 0.3 + normal * side * length * 0.05
        draw_polyline(coverage, np.array([hip, foot]), max(2, int(length * 0.07)))
        draw_polyline(
            premultiplied, np.array([hip, foot]), max(2, int(length * 0.07)), tuple(int(v * 255) for v in suit)
        )
        fin = np.array(
            [
                foot + normal * length * 0.04,
                foot - normal * length * 0.04,
                foot - axis * length * 0.22 - normal * length * 0.07,
                foot - axis * length * 0.22 + normal * length * 0.07,
            ]
        )
        _paint(coverage, premultiplied, fin, kit if rng.random() < 0.5 else suit)
    _bubbles(rng, f, head + axis * length * 0.1, int(rng.integers(5, 25)))


def _hose(rng, f, coverage, premultiplied):
    w, h, s = f.w, f.h, f.scale
    start = np.array([rng.uniform(0, w), rng.uniform(0, h)])
    angle = rng.uniform(0, 2 * math.pi)
    t = np.linspace(0, 1, 30)[:, None]
    length = rng.uniform(0.3, 1.0) * w
    direction = np.array([math.cos(angle), math.sin(angle)])
    bend = np.array([-direction[1], direction[0]]) * rng.uniform(-0.3, 0.3) * length * np.sin(math.pi * t)
    points = start + direction * length * t + bend
    width = max(2, int(rng.uniform(6, 22) * s))
    srgb = _KIT_SRGB[int(rng.integers(len(_KIT_SRGB)))] if rng.random() < 0.5 else _SUIT_SRGB[0]
    draw_polyline(coverage, points, width)
    draw_polyline(premultiplied, points, width, tuple(int(v * 255) for v in srgb))


def _robot(rng, f, coverage, premultiplied):
    w, h, s = f.w, f.h, f.scale
    centre = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h])
    size = rng.uniform(80, 260) * s
    angle = rng.uniform(-0.4, 0.4)
    body = ellipse_polygon(centre, (size * 0.7, size * 0.4), angle, n=8)  # an octagon: a boxy frame
    _paint(coverage, premultiplied, body, _KIT_SRGB[int(rng.integers(len(_KIT_SRGB)))])
    c, sn = math.cos(angle), math.sin(angle)
    offsets = [np.array([c, sn]) * size * 0.4 * side for side in (-1, 1)]
    return [(centre + o + np.array([-sn, c]) * size * 0.2, max(2.0, size * 0.07)) for o in offsets]


def _bubbles(rng, f, centre, count):
    """Rising bubbles: bright rims, clear middles, drawn straight onto the image (they hide little)."""
    ring = np.zeros((f.h, f.w), np.uint8)
    for _ in range(count):
        p = centre + np.array([rng.normal(0, 25 * f.scale + 2), -abs(rng.normal(0, 80 * f.scale + 4))])
        r = max(1.0, rng.uniform(1.5, 9.0) * f.scale)
        fill_circle(ring, p, r, int(rng.integers(120, 255)))
        fill_circle(ring, p, r * 0.6, 40)
    ys, xs = nonzero(ring)
    light = f.low.at(f.cone, ys, xs, nearest=True) * f.gain * 0.5
    f.image[ys, xs] += (ring[ys, xs].astype(np.float32) * (1 / 255) * light)[:, None] * linear((0.9, 0.95, 1.0))
