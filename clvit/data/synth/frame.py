"""One frame: the steps in the order things stand from the wall to the camera.

 1. the main line's geometry (the lamp and the challenge conditions are placed around it)
 2. water.lamp_and_water   lamp cones, the passage's distance map, colour cast, turbidity
 3. scene.rock             rock texture, relief, speleothems, flowstone, a sediment floor
 4. line.line_shadow       the line's shadow on the wall (not caveline)
 5. line.caveline          the line(s), knots, loops, tie-offs; the mask
 6. line.markers           arrows, cookies, REMs, reels (never caveline)
 7. scene.occluders        rock, columns or silt in front of the line (the mask loses them)
 8. distractors            divers, bubbles, hoses, robots
 9. water.backscatter      haze, marine snow, flakes
10. camera                 blur, exposure, white balance, vignetting, noise, distortion, compression
"""

from __future__ import annotations

import copy
import zlib
from typing import NamedTuple

import cv2
import numpy as np

from ...errors import ClvitError
from . import camera, distractors, line, scene, water
from .geometry import LowRes
from .presets import (
    BROAD_SITE,
    CHALLENGE_CONDITIONS,
    CHALLENGE_SITE,
    SITE_STYLES,
    SITES,
    BroadSpace,
    Look,
    sample_look,
    style_of,
)

STYLES = SITES + (CHALLENGE_SITE, BROAD_SITE)


def frame_rng(seed: int, site: str, index: int) -> np.random.Generator:
    """The generator of one frame: depends on (seed, site, index) only, never on the frame count."""
    return np.random.default_rng([seed, zlib.crc32(site.encode()), index])


def render_frame(
    style: str,
    rng: np.random.Generator,
    size=(960, 540),
    condition: str | None = None,
    *,
    space: BroadSpace | None = None,
    truth: str = "rope",
    **look,
):
    """Render one frame of a site style ('florida', 'mexico', 'spain', 'challenge') or of the broad space.

    Returns (image RGB uint8 HxWx3 - with the JPEG artefacts a camera leaves, mask uint8 HxW in
    {0, 1}, meta dict: the main line's visible polyline `points` [[x, y], ...] in px, `width_px`,
    every line in `lines`, `markers`, `condition`, ..., and for 'broad' every factor in `look`).
    For 'challenge' a `condition` from CHALLENGE_CONDITIONS may be given, else one is drawn. For
    'broad' the factors come from `space` (default: all of it), and keyword arguments pin any
    factor of `presets.Look`:

        render_frame("broad", rng, (320, 180), line_width_px=1.0, line_colour="white", water="neutral")

    The mask marks the whole rope (`truth` "rope") or only what a person can see of it ("seen":
    `seen_mask`, at twice the rendering time) - the judge of a labelling loop, where a line lost
    in the dark is no error of the model's.
    """
    _, image, mask, meta = render(style, rng, size, condition, space, look, truth=truth)
    return image, mask, meta


TRUTHS = ("rope", "seen")
# A stretch of rope whose mean contrast is under this many sRGB levels is not seen: where half of
# the blind raters of bench/seen_study.py saw a rope (8.8 levels, 90 % interval 7.6-10.2).
SEEN_LEVELS = 9.0
# A frame whose seen rope adds up to less than this share of the frame's width (px along the rope)
# shows no rope a person finds: where half the votes of bench/seen_study.py's whole-frame raters
# found it (72 px of 640, 90 % interval 50-96).
SEEN_LENGTH_SHARE = 0.11


def line_contrast(style: str, rng: np.random.Generator, size=(960, 540), condition=None, *, space=None, **look):
    """How visible the frame's lines are: the median over the mask of the largest per-channel
    difference (sRGB levels, 0-255) between the frame and the same frame rendered without its
    lines (the same draws, so only the ropes differ). A line under about 4 levels is below the
    sensor noise and JPEG steps: nobody can trace it, yet the mask still marks it. Arguments as
    render_frame; `rng` is copied first, so it is left as it was.

        >>> rng = np.random.default_rng(0)
        >>> line_contrast("broad", rng, (320, 180), line_colour="white", line_width_px=3.0, turbidity=0.0) > 100
        True
        >>> line_contrast("broad", rng, (320, 180), line_colour="black", water="tannic") < 8
        True
    """
    return render_twin(style, copy.deepcopy(rng), size, condition, space, look).contrast


class Twin(NamedTuple):
    """A frame and its twin rendered from the same draws with its ropes drawn aside (render_twin).
    `shown` and `sensed`: per pixel the largest per-channel sRGB difference (HxW float32) the ropes
    make in the frame as stored (after compression) and as the sensor recorded it (before)."""

    jpeg: bytes
    image: np.ndarray
    rope: np.ndarray
    meta: dict
    shown: np.ndarray
    sensed: np.ndarray
    bare: np.ndarray

    @property
    def contrast(self) -> float:
        """The median of `shown` over the rope (line_contrast); 0 without a rope."""
        return float(np.median(self.shown[self.rope > 0])) if self.rope.any() else 0.0

    @property
    def seen_difference(self) -> np.ndarray:
        """The difference the seen rule thresholds: where the rope both made a difference at the
        sensor and kept it through compression. In a dark, heavily compressed frame a faint rope
        shifts whole blocks by more than it itself differs from the wall, and those block steps
        are no rope a person can trace."""
        return cv2.min(self.shown, self.sensed)


def render_twin(style, rng, size, condition=None, space=None, fixed=None) -> Twin:
    """render's frame (whole-rope mask) and, from a copy of `rng`, the same frame without its
    ropes: what the contrast and the seen truth are measured from. Arguments as render."""
    bare_rng = copy.deepcopy(rng)
    jpeg, image, rope, meta, frame = _render(style, rng, size, condition, space, fixed)
    _, bare, _, _, bare_frame = _render(style, bare_rng, size, condition, space, fixed, lines=False)
    shown = _largest_channel_difference(image, bare)
    sensed = _largest_channel_difference(frame.uncompressed, bare_frame.uncompressed)
    return Twin(jpeg, image, rope, meta, shown, sensed, bare)


def _largest_channel_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    r, g, b = cv2.split(cv2.absdiff(a, b))  # |a - b| of two uint8 images fits in uint8
    return cv2.max(cv2.max(r, g), b).astype(np.float32)


def seen_mask(
    mask: np.ndarray,
    difference: np.ndarray,
    line_width_px: float,
    levels: float = SEEN_LEVELS,
    length_share: float = SEEN_LENGTH_SHARE,
):
    """The part of the rope a person can see: the mask pixels whose contrast, averaged over a
    short stretch of the line (a window 2 % of the frame wide, so sensor-level flicker along a
    thin rope does not cut it into dashes), is at least `levels` sRGB levels; runs shorter than
    the window are dropped. A run may step over gaps of up to 2 px: an interlaced frame's two
    fields lay a slanted rope's rows 3 px apart, which no pixel neighbourhood joins, yet a person
    sees one rope. What is left counts only if it adds up to `length_share` of the frame's width
    along the rope: a short faint stretch in a whole frame goes unnoticed. `difference`: what the
    ropes change (render_seen: `Twin.seen_difference`).

        >>> mask = np.zeros((20, 100), np.uint8); mask[10, 5:95] = 1
        >>> difference = np.zeros((20, 100), np.float32); difference[10, 5:50] = 30.0; difference[10, 50:95] = 2.0
        >>> seen = seen_mask(mask, difference, 1.0)
        >>> int(seen[10, :45].sum()), int(seen[10, 55:].sum())
        (40, 0)
    """
    h, w = mask.shape
    window = max(5, int(round(0.02 * w)) | 1)
    on = mask > 0
    weight = cv2.boxFilter(on.astype(np.float32), -1, (window, window), normalize=False)
    total = cv2.boxFilter(np.where(on, difference, 0).astype(np.float32), -1, (window, window), normalize=False)
    seen = (on & (total >= levels * np.maximum(weight, 1e-6))).astype(np.uint8)
    labels, run_px = seen_runs(seen)
    too_small = run_px < window * max(1.0, float(line_width_px))
    too_small[0] = False
    seen[too_small[labels]] = 0
    if seen.sum() < length_share * w * max(1.0, float(line_width_px)):
        seen[:] = 0
    return seen


def seen_runs(seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The runs of a seen mask, stepping over gaps of up to 2 px (see seen_mask): (a label per
    pixel, 0 off every run; seen pixels per label, label 0's count being 0)."""
    runs, labels = cv2.connectedComponents(cv2.dilate(seen, np.ones((3, 3), np.uint8)), connectivity=8)
    return labels, np.bincount(labels[seen > 0], minlength=runs)


def render(style, rng, size, condition=None, space=None, fixed=None, lines=True, truth="rope"):
    """render_frame, plus the JPEG bytes so the dataset writer stores exactly what it returns.
    With `lines` False the ropes are drawn onto a scratch copy (every draw and the mask as usual).
    `truth` "seen" renders the frame a second time without its ropes (from a copy of `rng`) and
    keeps only the rope a person can see (`seen_mask`); the meta then says `truth`, `seen_share`
    and `line_contrast` (what `line_contrast` gives for the frame, from the same two renders)."""
    if truth not in TRUTHS:
        raise ClvitError(f"truth {truth!r}: unknown (known: {', '.join(TRUTHS)})")
    if truth == "seen":
        jpeg, image, _, seen, meta = render_seen(style, rng, size, condition, space, fixed)
        return jpeg, image, seen, meta
    return _render(style, rng, size, condition, space, fixed, lines)[:4]


def _render(style, rng, size, condition, space, fixed, lines=True):
    """render's frame with its whole rope: (jpeg, image, mask, meta, the Frame it was made in)."""
    w, h = (int(v) for v in size)
    look = None
    if style == CHALLENGE_SITE:
        if condition is None:
            condition = CHALLENGE_CONDITIONS[int(rng.integers(len(CHALLENGE_CONDITIONS)))]
        if condition not in CHALLENGE_CONDITIONS:
            raise ClvitError(f"condition {condition!r}: unknown (known: {', '.join(CHALLENGE_CONDITIONS)})")
        site = SITES[int(rng.integers(len(SITES)))]
    elif style in SITES:
        condition, site = None, style
    elif style == BROAD_SITE:
        condition, site = None, style
        try:
            look = sample_look(rng, space or BroadSpace(), (w, h), **(fixed or {}))
        except (ValueError, KeyError) as exc:
            raise ClvitError(f"broad look: {exc}") from None
    else:
        raise ClvitError(f"site {style!r}: unknown (known: {', '.join(STYLES)})")
    if fixed and look is None:
        raise ClvitError(f"site {style!r}: look factors ({', '.join(fixed)}) apply to the broad space only")
    f = Frame(site, condition, rng, w, h, look)
    water.lamp_and_water(f)
    scene.rock(f)
    line.line_shadow(f)
    if lines:
        line.caveline(f)
    else:
        image, f.image = f.image, f.image.copy()
        line.caveline(f)
        f.image = image
    line.markers(f)
    scene.occluders(f)
    distractors.distractors(f)
    water.backscatter(f)
    jpeg, image = camera.camera(f)
    return jpeg, image, f.mask, f.meta(), f


def render_seen(style, rng, size, condition=None, space=None, fixed=None):
    """render with truth "seen", keeping both masks: (jpeg, image, rope mask, seen mask, meta)."""
    twin = render_twin(style, rng, size, condition, space, fixed)
    rope, meta = twin.rope, twin.meta
    seen = seen_mask(rope, twin.seen_difference, meta["width_px"])
    share = float(seen.sum()) / float(rope.sum()) if rope.any() else 1.0
    meta = {**meta, "truth": "seen", "seen_share": round(share, 3), "line_contrast": round(twin.contrast, 1)}
    return twin.jpeg, twin.image, rope, seen, meta


class Frame:
    """One frame under construction: the steps read and add attributes, and layer on `image`
    (linear RGB float32). `look` is None for the site styles."""

    def __init__(
        self, site: str, condition: str | None, rng: np.random.Generator, w: int, h: int, look: Look | None = None
    ):
        self.site, self.condition, self.rng, self.look = site, condition, rng, look
        self.st = SITE_STYLES[site] if look is None else style_of(look)
        self.w, self.h = w, h
        self.scale = w / 960.0
        self.tex = max(self.scale, 0.25)  # texture detail shrinks with the frame, down to what small frames hold
        self.low = LowRes(w, h)
        self.lsize = (self.low.lw, self.low.lh)
        self.points = line.caveline_points(rng, w, h, look)
        if look is None:
            self.width_px = max(line.MIN_LINE_PX, int(round(rng.uniform(*self.st.line_width_px_at_960) * self.scale)))
        else:
            self.width_px = float(look.line_width_px)
        chord = self.points[-1] - self.points[0]
        self.axis = (chord / max(float(np.linalg.norm(chord)), 1e-6)).astype(np.float32)
        self.normal = np.array([-self.axis[1], self.axis[0]], np.float32)
        self.markers_meta, self.shadow_offset, self.occluded = [], None, False
        self.falloff_exponent, self.horizon_y, self.tie_off_px = 2.0, None, None

    def meta(self) -> dict:
        out = {
            "style": self.site,
            "condition": self.condition,
            "points": [[round(float(x), 1), round(float(y), 1)] for x, y in self.points],
            "width_px": int(self.width_px) if self.look is None else round(float(self.width_px), 2),
            "lines": self.lines_meta,
            "markers": self.markers_meta,
            "occluded": bool(self.occluded),
            "line_rgb": [int(round(float(v) * 255)) for v in self.line_rgb],
            "lamp": {
                "x": round(float(self.lamp[0]), 1),
                "y": round(float(self.lamp[1]), 1),
                "radius_px": round(float(self.radius), 1),
            },
            "shadow_offset_px": None
            if self.shadow_offset is None
            else [round(float(v), 1) for v in self.shadow_offset],
            "jpeg_quality": self.jpeg_quality,
        }
        if self.look is not None:
            out["look"] = self.look.asdict()
            out["tie_off_px"] = self.tie_off_px
        return out
