"""The caveline: where it runs (sag and wander between tie-offs, junctions, T's, a jump line crossing),
how it looks (diameter from sub-pixel to thick, colour, wear, laid-rope twist, fuzz, knots, slack
loops, tie-offs on rock), its shadow, and what is clipped onto it (arrows, cookies, REMs, reels).

The mask is what the rope covers: every pixel whose centre lies within half the rope's diameter of
its centre line (at least half a pixel, so a sub-pixel line still has a one-pixel mask), minus
whatever is in front of it. The site styles draw with OpenCV's integer thickness as they always did.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .geometry import (
    AA_ONE,
    AA_SHIFT,
    arrow_polygon,
    composite,
    draw_polyline,
    ellipse_polygon,
    fill_circle,
    fill_polygon,
    linear,
    nonzero,
    point_along,
    polyline_band,
    polyline_length,
    rock_blob,
)
from .presets import LINE_COLOURS, MARKER_COLOURS

MIN_LINE_PX = 2  # site styles: thinner masks vanish when a dataset is resized for training
POINTS_PER_LINE = 40


def _visible(dense, w, h):
    """The part of a densely sampled curve inside the frame, thinned to about POINTS_PER_LINE points."""
    inside = (dense[:, 0] >= 0) & (dense[:, 0] <= w - 1) & (dense[:, 1] >= 0) & (dense[:, 1] <= h - 1)
    idx = np.flatnonzero(inside)
    if len(idx) < 2:
        return None
    visible = dense[max(idx[0] - 1, 0) : min(idx[-1] + 1, len(dense) - 1) + 1]
    keep = list(range(0, len(visible), max(1, len(visible) // POINTS_PER_LINE)))
    if keep[-1] != len(visible) - 1:
        keep.append(len(visible) - 1)
    pts = visible[keep]
    pts[:, 0] = np.clip(pts[:, 0], 0, w - 1)
    pts[:, 1] = np.clip(pts[:, 1], 0, h - 1)
    return pts.astype(np.float32)


def _span(rng, start, end, sag_fraction, wander_fraction, diag):
    """A span between two tie-offs: quadratic sag (like a catenary) pulled down the image, plus a
    slow sideways wander for lines that are not taut."""
    direction = (end - start) / max(float(np.linalg.norm(end - start)), 1e-6)
    normal = np.array([-direction[1], direction[0]])
    if normal[1] < 0:  # gravity pulls the sag down the image
        normal = -normal
    t = np.linspace(0.0, 1.0, 1200)[:, None]
    sag = sag_fraction * np.linalg.norm(end - start)
    dense = start + (end - start) * t + normal * (sag * 4 * t * (1 - t))
    if wander_fraction:
        k1, k2 = rng.uniform(0.5, 2.0), rng.uniform(2.0, 4.0)
        p1, p2 = rng.uniform(0, 2 * math.pi, 2)
        wave = np.sin(2 * math.pi * k1 * t + p1) + 0.4 * np.sin(2 * math.pi * k2 * t + p2)
        dense = dense + normal * (wander_fraction * diag * wave)
    return dense


def caveline_points(rng, w, h, look=None) -> np.ndarray:
    """Visible part of the main line as Nx2 px points (a broad frame's wandering line is redrawn
    until enough of it is in view)."""
    diag = math.hypot(w, h)
    for attempt in range(20):
        centre = np.array([rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h])
        angle = rng.uniform(0, math.pi)
        direction = np.array([math.cos(angle), math.sin(angle)])
        start = centre - direction * diag * rng.uniform(0.8, 1.4)
        tie_off_in_view = rng.random() < 0.12
        if look is not None:
            tie_off_in_view = look.tie_off
        end = centre + direction * diag * (rng.uniform(0.15, 0.35) if tie_off_in_view else rng.uniform(0.8, 1.4))
        sag = rng.uniform(0.0, 0.07)
        if look is None:  # through `centre`, inside the frame: always in view
            return _visible(_span(rng, start, end, sag, 0.0, diag), w, h)
        wander = look.curvature if attempt < 19 else 0.0
        pts = _visible(_span(rng, start, end, look.sag, wander, diag), w, h)
        if pts is not None and polyline_length(pts) > 0.25 * min(w, h):
            return pts
    return pts


def extra_lines(f) -> list[np.ndarray]:
    """Lines beside the main one: a junction (a branch at a shallow angle), a T (a branch across),
    or a jump line crossing the frame."""
    rng, w, h, layout = f.rng, f.w, f.h, f.look.line_layout
    if layout == "single":
        return []
    diag = math.hypot(w, h)
    if layout == "crossing":
        for _ in range(8):
            pts = caveline_points(rng, w, h, f.look)
            if pts is not None and len(pts) >= 2:
                return [pts]
        return []
    p, d = point_along(f.points, rng.uniform(0.25, 0.75))
    turn = rng.uniform(0.35, 1.0) if layout == "junction" else rng.uniform(1.35, 1.8)
    turn *= 1 if rng.random() < 0.5 else -1
    c, s = math.cos(turn), math.sin(turn)
    branch = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
    end = p + branch * diag * rng.uniform(0.6, 1.4)
    dense = _span(rng, p, end, rng.uniform(0, 0.08), f.look.curvature * rng.uniform(0, 1), diag)
    pts = _visible(dense, w, h)
    return [] if pts is None else [pts]


def line_shadow(f):
    """The line's shadow on the wall (the lamp is off-axis). In 'shadow' frames it is dark and
    close, so it reads as a second line - but it is not caveline."""
    rng, w, h = f.rng, f.w, f.h
    strong = f.condition == "shadow"
    if not (strong or rng.random() < 0.3):
        return
    width = max(1, int(round(f.width_px)))
    off = (rng.uniform(3, 7) if strong else rng.uniform(2, 5)) * width + 4 * f.scale
    f.shadow_offset = f.normal * off * (1 if rng.random() < 0.5 else -1)
    shadow = np.zeros((h, w), np.uint8)
    draw_polyline(shadow, f.points + f.shadow_offset, width + (1 if strong else 2))
    blur_px = 0.5 + (0.3 if strong else 1.2) * width
    shadow = cv2.stackBlur(shadow, (2 * int(2 * blur_px) + 1,) * 2)  # Gaussian-like, cost independent of size
    strength = rng.uniform(0.75, 0.95) if strong else rng.uniform(0.2, 0.45)
    ys, xs = nonzero(shadow)
    f.image[ys, xs] *= 1 - strength * (shadow[ys, xs].astype(np.float32)[:, None] * (1 / 255))


def caveline(f):
    """The line: anti-aliased, lit by the lamp, a brighter core along its round top. The mask is
    the same polyline at the same thickness."""
    if f.look is not None:
        return ropes(f)
    rng, w, h, st = f.rng, f.w, f.h, f.st
    colour = np.asarray(st.line_colours[int(rng.integers(len(st.line_colours)))], np.float32)
    colour = np.clip(colour * rng.uniform(*st.line_brightness) + rng.normal(0, 0.03, 3), 0, 1)
    if f.condition == "low_contrast":  # a line the colour of the rock around it
        rock = np.sqrt((f.rock_light + f.rock_dark) / 2) * f.tint
        colour = np.clip(rock * rng.uniform(1.05, 1.25), 0, 1)
        f.width_px = max(MIN_LINE_PX, int(round(rng.uniform(2, 5) * f.scale)))
    f.line_rgb = colour.astype(np.float32)
    coverage = np.zeros((h, w), np.uint8)
    draw_polyline(coverage, f.points, f.width_px)
    ys, xs = nonzero(coverage)
    glow = 0.8 + 0.3 * f.detail[ys, xs]
    if f.width_px >= 4:
        core = np.zeros((h, w), np.uint8)
        draw_polyline(core, f.points, max(1, f.width_px // 3))
        glow *= 1 + 0.35 * core[ys, xs].astype(np.float32) * (1 / 255)
    composite(
        f.image,
        ys,
        xs,
        coverage[ys, xs].astype(np.float32) * (1 / 255),
        linear(f.line_rgb) * f.low.at(f.line_light, ys, xs) * glow[:, None],
    )
    f.mask = np.zeros((h, w), np.uint8)
    draw_polyline(f.mask, f.points, f.width_px, value=1, antialias=False)
    f.lines_meta = [_line_meta(f.points, f.width_px, f.line_rgb)]


def _line_meta(points, width_px, srgb):
    return {
        "points": [[round(float(x), 1), round(float(y), 1)] for x, y in points],
        "width_px": round(float(width_px), 2),
        "line_rgb": [int(round(float(v) * 255)) for v in srgb],
    }


def ropes(f):
    """Broad frames: every line as laid rope at its exact diameter, with knots, a slack loop and a
    tie-off when the look asks for them."""
    rng, look = f.rng, f.look
    f.line_rgb = np.asarray(look.line_srgb, np.float32)
    f.mask = np.zeros((f.h, f.w), np.uint8)
    lines = [(f.points, f.width_px, f.line_rgb)]
    for pts in extra_lines(f):
        width = f.width_px * rng.uniform(0.5, 1.5)
        srgb = (
            f.line_rgb
            if rng.random() < 0.5
            else np.asarray(list(LINE_COLOURS.values())[int(rng.integers(len(LINE_COLOURS)))], np.float32)
        )
        lines.append((pts, max(width, 0.3 * f.scale), srgb))
    if look.tie_off:
        _tie_off_rock(f)
    for pts, width, srgb in lines:
        draw_rope(f, pts, width, srgb)
    if look.loop:
        p, d = point_along(f.points, rng.uniform(0.2, 0.8))
        radius = max(3.0, f.width_px * rng.uniform(4, 12), 6 * f.scale)
        normal = np.array([-d[1], d[0]]) * (1 if rng.random() < 0.5 else -1)
        t = np.linspace(0, 2 * math.pi, 33)[:, None]
        centre = p + normal * radius
        loop = centre - normal * radius * np.cos(t) + d * radius * np.sin(t) * rng.uniform(0.6, 1.2)
        lines.append((loop.astype(np.float32), f.width_px, f.line_rgb))
        draw_rope(f, lines[-1][0], f.width_px, f.line_rgb)
    for _ in range(look.knots):
        p, d = point_along(f.points, rng.uniform(0.1, 0.9))
        axes = (max(1.0, f.width_px * rng.uniform(1.2, 2.2)), max(0.8, f.width_px * rng.uniform(0.9, 1.5)))
        knot = ellipse_polygon(p, axes, math.atan2(d[1], d[0]))
        coverage = np.zeros((f.h, f.w), np.uint8)
        fill_polygon(coverage, knot)
        ys, xs = nonzero(coverage)
        composite(
            f.image,
            ys,
            xs,
            coverage[ys, xs] * np.float32(1 / 255),
            linear(f.line_rgb) * 0.8 * f.low.at(f.line_light, ys, xs),
        )
        fill_polygon(f.mask, knot, 1, antialias=False)
    f.lines_meta = [_line_meta(p, wd, c) for p, wd, c in lines]


def draw_rope(f, points, width_px: float, srgb):
    """One rope of diameter `width_px` (any positive value) along `points`, onto the image and the mask.

    Coverage is the length of the pixel's row that the rope covers: 1 inside, a linear ramp over the
    last pixel at the edge, and for a rope thinner than a pixel its diameter as a fraction of one.
    """
    look = f.look
    ys, xs, across, along = polyline_band(points, max(width_px, 1.0) / 2 + 1.0, (f.h, f.w))
    if not len(ys):
        return
    dist = np.abs(across)
    if width_px >= 1:
        coverage = np.clip(width_px / 2 + 0.5 - dist, 0, 1)
    else:
        coverage = width_px * np.clip(1 - dist, 0, 1)
    grain = f.detail[ys, xs]
    if look.fuzz:  # frayed fibres: the edge flickers in and out
        edge = np.clip(1 - np.abs(dist - width_px / 2), 0, 1)
        coverage = np.clip(coverage + look.fuzz * edge * (grain - 0.85) * 4, 0, 1)
    radius = width_px / 2 + 0.5
    shade = 0.7 + 0.45 * np.sqrt(np.clip(1 - (dist / radius) ** 2, 0, 1))  # round rope: its top catches the lamp
    if look.twist and width_px >= 2:  # laid strands: slanted stripes, one strand per diameter or so
        period = max(2.5, 1.2 * width_px)
        shade *= 1 - look.twist * 0.5 * (1 + np.sin(2 * math.pi * (along + across) / period))
    colour = linear(srgb)[None, :] * np.ones((len(ys), 1), np.float32)
    if look.line_wear == "dirty":  # patches of mud and algae along the rope
        phase = f.rng.uniform(0, 2 * math.pi, 2)
        patches = 0.5 + 0.5 * np.sin(along * 0.05 + phase[0]) * np.sin(along * 0.013 + phase[1])
        colour *= (1 - 0.6 * patches)[:, None] * np.array([1.0, 0.9, 0.7], np.float32) + 0.6 * patches[:, None] * 0.3
    lit = f.low.at(f.line_light, ys, xs) * ((0.8 + 0.3 * grain) * shade)[:, None]
    composite(f.image, ys, xs, coverage.astype(np.float32), colour * lit)
    on = dist <= max(width_px, 1.0) / 2
    f.mask[ys[on], xs[on]] = 1


def _tie_off_rock(f):
    """The main line ends on a rock in view: the rock behind its last point, lit like the wall."""
    rng, end = f.rng, f.points[-1]
    radius = rng.uniform(0.04, 0.09) * f.w
    poly = rock_blob(rng, end + rng.normal(0, 0.3 * radius, 2), radius)
    coverage = np.zeros((f.h, f.w), np.uint8)
    fill_polygon(coverage, poly)
    ys, xs = nonzero(coverage)
    colour = linear(f.st.speleothem_colour) * f.low.at(f.line_light, ys, xs) * (0.5 + 0.5 * f.shade[ys, xs, None])
    composite(f.image, ys, xs, coverage[ys, xs] * np.float32(1 / 255), colour)
    f.tie_off_px = [round(float(end[0]), 1), round(float(end[1]), 1)]


def markers(f):
    """Arrows, cookies and REMs clipped onto the line, and a reel: in front of it, never caveline."""
    rng, w, h, scale = f.rng, f.w, f.h, f.scale
    coverage = np.zeros((h, w), np.uint8)
    premultiplied = np.zeros((h, w, 3), np.uint8)  # colour x coverage, so overlaps stay right
    blocked = np.zeros((h, w), np.uint8)
    count = int(rng.choice([0, 0, 1, 1, 1, 2, 3]))
    if f.look is not None:
        count = f.look.markers
    for _ in range(count):
        p, d = point_along(f.points, rng.uniform(0.1, 0.9))
        if rng.random() < 0.5:
            d = -d
        kind = "arrow" if rng.random() < 0.6 else "cookie"
        if f.look is not None and rng.random() < 0.25:
            kind = "rem"
        colour = tuple(int(v * 255) for v in MARKER_COLOURS[int(rng.integers(len(MARKER_COLOURS)))])
        if kind == "arrow":
            size_px = max(6.0, rng.uniform(24, 40) * scale + 2 * f.width_px)
            poly = arrow_polygon(p + d * size_px * 0.5, d, size_px, size_px * rng.uniform(0.35, 0.5))
            fill_polygon(coverage, poly)
            fill_polygon(premultiplied, poly, colour)
            fill_polygon(blocked, poly, 1, antialias=False)
        elif kind == "cookie":
            r = max(3.0, rng.uniform(9, 16) * scale + f.width_px)
            centre = tuple(int(v) for v in np.round(p * AA_ONE))
            cv2.circle(coverage, centre, int(r * AA_ONE), 255, -1, cv2.LINE_AA, AA_SHIFT)
            cv2.circle(premultiplied, centre, int(r * AA_ONE), colour, -1, cv2.LINE_AA, AA_SHIFT)
            cv2.circle(blocked, centre, int(r * AA_ONE), 1, -1, cv2.LINE_8, AA_SHIFT)
            size_px = 2 * r
        else:  # referencing exit marker: a small rectangle clipped across the line
            size_px = max(5.0, rng.uniform(18, 34) * scale + 2 * f.width_px)
            poly = ellipse_polygon(p, (size_px * 0.5, size_px * 0.3), math.atan2(d[1], d[0]), n=4)
            fill_polygon(coverage, poly)
            fill_polygon(premultiplied, poly, colour)
            fill_polygon(blocked, poly, 1, antialias=False)
        f.markers_meta.append(
            {
                "kind": kind,
                "x": round(float(p[0]), 1),
                "y": round(float(p[1]), 1),
                "size_px": round(float(size_px), 1),
                "angle_deg": round(math.degrees(math.atan2(d[1], d[0])), 1),
            }
        )
    if f.look is not None and f.look.reel:  # a reel still paying out line: a spool with a handle
        p, d = point_along(f.points, rng.uniform(0.6, 0.95))
        r = max(4.0, rng.uniform(18, 40) * scale)
        colour = tuple(int(v * 255) for v in MARKER_COLOURS[int(rng.integers(len(MARKER_COLOURS)))])
        handle = np.array([p, p + d * 2.2 * r + np.array([-d[1], d[0]]) * 0.5 * r], np.float32)
        for layer, value, aa in ((coverage, 255, True), (premultiplied, colour, True), (blocked, 1, False)):
            fill_circle(layer, p, r, value, aa)
            draw_polyline(layer, handle, max(2, int(0.25 * r)), value, aa)
        f.markers_meta.append(
            {
                "kind": "reel",
                "x": round(float(p[0]), 1),
                "y": round(float(p[1]), 1),
                "size_px": round(2 * r, 1),
                "angle_deg": round(math.degrees(math.atan2(d[1], d[0])), 1),
            }
        )
    if f.markers_meta:
        ys, xs = nonzero(coverage)
        a = coverage[ys, xs].astype(np.float32)
        albedo = linear(np.clip(premultiplied[ys, xs] / np.maximum(a, 1)[:, None], 0, 1))
        lit = f.low.at(f.line_light, ys, xs) * (0.8 + 0.3 * f.detail[ys, xs, None])
        composite(f.image, ys, xs, a * (1 / 255), albedo * lit)
        f.mask[blocked > 0] = 0
