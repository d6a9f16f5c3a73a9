"""What a frame looks like: the three site styles, CL-Challenge, and the broad space.

A site style (florida, mexico, spain, after the paper's Fig. 3) is a narrow look: one water, one
rock, one line colour and width range. The broad space spans what real cave footage shows; every
frame drawn from it gets its own `Look` (every factor sampled, all of them written to the frame's
metadata), and a `Family` names a region of the space (a water cast, a line colour and width range,
a scene type) that a generalisation experiment holds out:

    >>> space = BroadSpace()
    >>> train, test = space.without(FAMILIES["tannic"]), space.only(FAMILIES["tannic"])
    >>> look = sample_look(np.random.default_rng(0), test, (960, 540))
    >>> look.water
    'tannic'
    >>> sample_look(np.random.default_rng(0), train, (960, 540)).water != 'tannic'
    True

Colours are sRGB in [0, 1]; widths are px in a 960 px wide frame unless the name says otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

SITES = ("florida", "mexico", "spain")
CHALLENGE_SITE = "challenge"
BROAD_SITE = "broad"
CHALLENGE_CONDITIONS = ("low_contrast", "over_saturation", "shadow", "outside_light", "scattering")

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class SiteStyle:
    """What sets one cave apart. Colours are sRGB in [0, 1]; widths are px in a 960 px wide frame."""

    rock_light: RGB
    rock_dark: RGB
    water_attenuation_per_m: RGB  # red goes first: distant rock turns blue-green
    haze: RGB
    line_colours: tuple[RGB, ...]
    line_width_px_at_960: tuple[float, float]
    line_brightness: tuple[float, float]  # range of the line's albedo scale: old lines darken
    stalactites: tuple[int, int]
    columns: tuple[int, int]
    flowstone: float  # strength of vertical streaks on the walls
    speleothem_colour: RGB


SITE_STYLES = {
    "florida": SiteStyle(
        rock_light=(0.60, 0.54, 0.44),
        rock_dark=(0.30, 0.26, 0.20),
        water_attenuation_per_m=(0.24, 0.11, 0.20),
        haze=(0.30, 0.34, 0.24),
        line_colours=((0.80, 0.80, 0.75), (0.68, 0.68, 0.64), (0.76, 0.73, 0.62), (0.88, 0.88, 0.85)),
        line_width_px_at_960=(2.0, 4.0),
        line_brightness=(0.45, 0.95),
        stalactites=(0, 2),
        columns=(0, 0),
        flowstone=0.1,
        speleothem_colour=(0.62, 0.58, 0.50),
    ),
    "mexico": SiteStyle(
        rock_light=(0.86, 0.83, 0.75),
        rock_dark=(0.62, 0.58, 0.50),
        water_attenuation_per_m=(0.22, 0.07, 0.05),
        haze=(0.18, 0.30, 0.40),
        line_colours=((0.96, 0.86, 0.14), (0.92, 0.78, 0.18), (0.98, 0.92, 0.30)),
        line_width_px_at_960=(6.0, 11.0),
        line_brightness=(0.75, 1.05),
        stalactites=(6, 20),
        columns=(1, 3),
        flowstone=0.35,
        speleothem_colour=(0.88, 0.85, 0.78),
    ),
    "spain": SiteStyle(
        rock_light=(0.54, 0.49, 0.44),
        rock_dark=(0.34, 0.26, 0.20),
        water_attenuation_per_m=(0.20, 0.09, 0.12),
        haze=(0.24, 0.31, 0.30),
        line_colours=((1.00, 0.50, 0.10), (0.96, 0.40, 0.08), (1.00, 0.58, 0.16)),
        line_width_px_at_960=(5.0, 10.0),
        line_brightness=(0.75, 1.05),
        stalactites=(0, 4),
        columns=(0, 1),
        flowstone=0.15,
        speleothem_colour=(0.64, 0.58, 0.50),
    ),
}

MARKER_COLOURS = (
    (0.12, 0.12, 0.12),
    (0.95, 0.45, 0.08),
    (0.95, 0.95, 0.92),
    (0.15, 0.35, 0.80),
    (0.85, 0.12, 0.10),
    (0.95, 0.85, 0.15),
)

# --------------------------------------------------------------------------------------------
# The broad space
# --------------------------------------------------------------------------------------------

# water: attenuation per metre (r, g, b) and the colour of the haze it scatters back
WATER_CASTS = {
    "clear_blue": ((0.32, 0.07, 0.04), (0.10, 0.24, 0.40)),
    "blue_green": ((0.26, 0.07, 0.10), (0.14, 0.30, 0.32)),
    "green": ((0.28, 0.06, 0.24), (0.18, 0.34, 0.16)),
    "tannic": ((0.10, 0.22, 0.48), (0.36, 0.24, 0.10)),
    "neutral": ((0.06, 0.06, 0.06), (0.25, 0.25, 0.25)),  # almost no cast: for tests and references
}
LINE_COLOURS = {
    "white": (0.93, 0.93, 0.91),
    "grey": (0.62, 0.62, 0.60),
    "yellow": (0.96, 0.86, 0.14),
    "orange": (1.00, 0.50, 0.10),
    "green": (0.35, 0.85, 0.25),
    "black": (0.10, 0.10, 0.10),
}
LINE_WEAR = ("new", "faded", "dirty")
MIN_LINE_PX = 0.5  # in the frame's pixels: thinner is invisible at that size, yet its mask would say "line"
LINE_LAYOUTS = ("single", "junction", "tee", "crossing")
DISTRACTORS = ("diver", "bubbles", "hose", "robot")


@dataclass(frozen=True)
class Scene:
    """Rock and the passage's shape. `void_size` is the open passage's radius as a fraction of the
    width (where the walls recede into darkness), `floor` a sediment floor across the lower part."""

    rock_light: RGB
    rock_dark: RGB
    speleothem_colour: RGB
    stalactites: tuple[int, int] = (0, 2)
    columns: tuple[int, int] = (0, 0)
    flowstone: float = 0.1
    void_size: tuple[float, float] = (0.12, 0.35)
    void_depth_m: tuple[float, float] = (3.0, 8.0)
    floor: bool = False
    grain: float = 1.0  # fine texture strength


SCENES = {
    "rock": Scene((0.58, 0.54, 0.48), (0.28, 0.25, 0.21), (0.62, 0.58, 0.50)),
    "sediment": Scene((0.70, 0.64, 0.52), (0.42, 0.37, 0.29), (0.66, 0.60, 0.50), floor=True, grain=0.6),
    "clay": Scene((0.56, 0.40, 0.26), (0.32, 0.21, 0.13), (0.60, 0.46, 0.32), grain=0.35, flowstone=0.0),
    "flowstone": Scene((0.86, 0.80, 0.68), (0.58, 0.52, 0.42), (0.88, 0.84, 0.74), flowstone=0.6, stalactites=(0, 4)),
    "speleothems": Scene(
        (0.84, 0.81, 0.74), (0.58, 0.54, 0.47), (0.90, 0.87, 0.80), stalactites=(8, 24), columns=(1, 4), flowstone=0.3
    ),
    "restriction": Scene(
        (0.50, 0.45, 0.38), (0.24, 0.21, 0.17), (0.55, 0.50, 0.42), void_size=(0.03, 0.08), void_depth_m=(0.5, 2.0)
    ),
    "open_water": Scene(
        (0.46, 0.43, 0.38),
        (0.22, 0.20, 0.17),
        (0.50, 0.46, 0.40),
        void_size=(0.6, 1.1),
        void_depth_m=(8.0, 20.0),
        grain=0.7,
    ),
}


@dataclass(frozen=True)
class Family:
    """A region of the broad space: a frame is in it when every given factor is (None: any)."""

    water: tuple[str, ...] | None = None
    line_colours: tuple[str, ...] | None = None
    line_width_px_at_960: tuple[float, float] | None = None
    scenes: tuple[str, ...] | None = None

    def contains(self, look: Look) -> bool:
        return (
            (self.water is None or look.water in self.water)
            and (self.line_colours is None or look.line_colour in self.line_colours)
            and (
                self.line_width_px_at_960 is None
                or self.line_width_px_at_960[0] <= look.line_width_px_at_960 <= self.line_width_px_at_960[1]
            )
            and (self.scenes is None or look.scene in self.scenes)
        )


FAMILIES = {
    "tannic": Family(water=("tannic",)),
    "green_water": Family(water=("green",)),
    "thin_white": Family(line_colours=("white",), line_width_px_at_960=(0.5, 2.0)),
    "green_line": Family(line_colours=("green",)),
    "open_water": Family(scenes=("open_water",)),
    "clay": Family(scenes=("clay",)),
}


@dataclass(frozen=True)
class BroadSpace:
    """The ranges each factor is drawn from. `exclude` families are never drawn (a draw that lands
    in one is redrawn), so a training set can leave out what a test set holds."""

    water: tuple[str, ...] = ("clear_blue", "blue_green", "green", "tannic")
    line_colours: tuple[str, ...] = ("white", "grey", "yellow", "orange", "green", "black")
    line_width_px_at_960: tuple[float, float] = (0.5, 8.0)
    scenes: tuple[str, ...] = tuple(s for s in SCENES)
    distractor_rate: float = 0.35  # chance of each frame having one or more distractors
    exclude: tuple[Family, ...] = ()

    def only(self, family: Family) -> BroadSpace:
        """This space narrowed to `family` (what a held-out test set is drawn from)."""

        def pick(mine, theirs):
            return mine if theirs is None else tuple(v for v in mine if v in theirs) or tuple(theirs)

        width = self.line_width_px_at_960
        if family.line_width_px_at_960 is not None:
            width = family.line_width_px_at_960
        return dataclasses.replace(
            self,
            water=pick(self.water, family.water),
            line_colours=pick(self.line_colours, family.line_colours),
            line_width_px_at_960=width,
            scenes=pick(self.scenes, family.scenes),
        )

    def without(self, *families: Family) -> BroadSpace:
        """This space with `families` left out (what a training set is drawn from)."""
        return dataclasses.replace(self, exclude=self.exclude + tuple(families))


@dataclass
class Look:
    """Every factor of one broad frame; `asdict()` is what lines.jsonl records under "look"."""

    scene: str
    water: str
    attenuation_per_m: RGB
    haze_srgb: RGB
    turbidity: float  # 0 clear .. 1 silt-out: haze, backscatter, blur
    lights: int  # lamps on the vehicle (1 or 2)
    hot_spot: float  # strength of the lamp's bright centre
    falloff_exponent: float  # light falls as 1 / d ** this (2 for a point source)
    ambient: float  # light beyond the lamp's cone (0: darkness)
    line_colour: str
    line_srgb: RGB
    line_wear: str  # new, faded or dirty
    line_width_px_at_960: float
    line_width_px: float  # in this frame's pixels: the width at 960 scaled, at least MIN_LINE_PX
    line_layout: str  # single, junction, tee or crossing
    sag: float  # of the span, as a fraction of its length
    curvature: float  # lateral wander between tie-offs, fraction of the frame diagonal
    twist: float  # contrast of the laid rope's strands
    fuzz: float  # frayed fibres at the rope's edge
    loop: bool  # a slack loop
    knots: int
    tie_off: bool  # the line ends on a rock in view
    markers: int  # arrows, cookies and REMs
    reel: bool
    silt_cloud: bool  # a cloud of silt hiding part of the line
    distractors: tuple[str, ...]
    exposure: float
    white_balance: RGB  # per-channel gains the camera applies
    noise_sigma: float
    defocus_sigma_px: float
    motion_blur_px: float
    distortion_k1: float  # radial lens distortion (barrel < 0)
    vignetting: float
    jpeg_quality: int
    video_blocks: bool  # a second, blocky compression pass like a video codec's
    interlaced: bool
    rolling_shutter_px: float  # horizontal skew from top to bottom row

    def asdict(self) -> dict:
        out = {}
        for k, v in dataclasses.asdict(self).items():
            if isinstance(v, float):
                v = round(v, 4)
            elif isinstance(v, tuple):
                v = [round(x, 4) if isinstance(x, float) else x for x in v]
            out[k] = v
        return out


LOOK_FIELDS = tuple(f.name for f in dataclasses.fields(Look))
MAX_REDRAWS = 200


def sample_look(rng: np.random.Generator, space: BroadSpace, size, **fixed) -> Look:
    """One frame's factors drawn from `space`; `fixed` pins any Look field (e.g. line_width_px=1.0,
    line_colour="white", water="neutral"). Draws landing in an excluded family are redrawn."""
    unknown = set(fixed) - set(LOOK_FIELDS)
    if unknown:
        raise ValueError(f"unknown look factors: {', '.join(sorted(unknown))}")
    for _ in range(MAX_REDRAWS):
        look = _draw_look(rng, space, size, fixed)
        if not any(f.contains(look) for f in space.exclude):
            return look
    raise ValueError("the broad space's exclusions leave (almost) nothing to draw")


def _draw_look(rng, space: BroadSpace, size, fixed) -> Look:
    w, _ = size
    scale = w / 960.0

    def choose(options):
        return options[int(rng.integers(len(options)))]

    water = fixed.get("water") or choose(space.water)
    attenuation, haze = WATER_CASTS[water]
    attenuation = tuple(float(a * rng.uniform(0.7, 1.4)) for a in attenuation)
    turbidity = float(rng.uniform(0.0, 1.0) ** 2.5)  # mostly clear, now and then a silt-out
    line_colour = fixed.get("line_colour") or choose(space.line_colours)
    wear = choose(LINE_WEAR)
    srgb = np.asarray(LINE_COLOURS[line_colour], np.float64)
    if wear == "faded":
        srgb = srgb + (srgb.mean() - srgb) * rng.uniform(0.3, 0.7)
    elif wear == "dirty":
        srgb = srgb * rng.uniform(0.5, 0.8) * np.array([1.0, 0.92, 0.78])
    srgb = np.clip(srgb * rng.uniform(0.85, 1.05) + rng.normal(0, 0.02, 3), 0, 1)
    lo, hi = space.line_width_px_at_960
    width_960 = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))  # thin lines as often as thick ones
    motion = float(rng.uniform(2, 14) * scale) if rng.random() < 0.2 else 0.0
    distractors = ()
    if rng.random() < space.distractor_rate:
        picks = rng.random(len(DISTRACTORS)) < 0.4
        picks[int(rng.integers(len(DISTRACTORS)))] = True
        distractors = tuple(d for d, p in zip(DISTRACTORS, picks, strict=True) if p)
    look = dict(
        scene=choose(space.scenes),
        water=water,
        attenuation_per_m=attenuation,
        haze_srgb=tuple(haze),
        turbidity=turbidity,
        lights=int(1 + (rng.random() < 0.4)),
        hot_spot=float(rng.uniform(0.1, 1.2)),
        falloff_exponent=float(rng.uniform(1.4, 2.4)),
        ambient=float(rng.uniform(0.0, 0.05) ** 1.5),
        line_colour=line_colour,
        line_srgb=tuple(float(v) for v in srgb),
        line_wear=wear,
        line_width_px_at_960=width_960,
        line_width_px=max(width_960 * scale, MIN_LINE_PX),
        line_layout=choose(LINE_LAYOUTS) if rng.random() < 0.45 else "single",
        sag=float(rng.uniform(0.0, 0.12)),
        curvature=float(rng.uniform(0.0, 0.05)),
        twist=float(rng.uniform(0.0, 0.5)),
        fuzz=float(rng.uniform(0.0, 0.5)),
        loop=bool(rng.random() < 0.12),
        knots=int(rng.choice([0, 0, 0, 1, 2])),
        tie_off=bool(rng.random() < 0.2),
        markers=int(rng.choice([0, 0, 1, 1, 2, 3, 4])),
        reel=bool(rng.random() < 0.08),
        silt_cloud=bool(rng.random() < 0.15),
        distractors=distractors,
        exposure=float(math.exp(rng.uniform(math.log(0.45), math.log(2.5)))),
        white_balance=tuple(float(v) for v in rng.uniform(0.75, 1.3, 3)),
        noise_sigma=float(rng.uniform(0.004, 0.05)),
        defocus_sigma_px=float(rng.uniform(0.3, 2.5) * max(scale, 0.4)),
        motion_blur_px=motion,
        distortion_k1=float(rng.uniform(-0.3, 0.1)) if rng.random() < 0.3 else 0.0,
        vignetting=float(rng.uniform(0.0, 0.7)),
        jpeg_quality=int(rng.integers(20, 96)),
        video_blocks=bool(rng.random() < 0.2),
        interlaced=bool(rng.random() < 0.1),
        rolling_shutter_px=float(rng.uniform(-12, 12) * scale) if rng.random() < 0.15 else 0.0,
    )
    look.update(fixed)
    if "line_width_px_at_960" in fixed and "line_width_px" not in fixed:
        look["line_width_px"] = max(float(fixed["line_width_px_at_960"]) * scale, MIN_LINE_PX)
    if "line_width_px" in fixed and "line_width_px_at_960" not in fixed:
        look["line_width_px_at_960"] = float(fixed["line_width_px"]) / scale
    if "line_colour" in fixed and "line_srgb" not in fixed:
        look["line_srgb"] = LINE_COLOURS[fixed["line_colour"]]
        look["line_wear"] = fixed.get("line_wear", "new")
    if "water" in fixed and "attenuation_per_m" not in fixed:
        look["attenuation_per_m"], look["haze_srgb"] = WATER_CASTS[fixed["water"]]
    return Look(**look)


def style_of(look: Look) -> SiteStyle:
    """The site style a broad frame's rock, water and line steps read."""
    scene = SCENES[look.scene]
    return SiteStyle(
        rock_light=scene.rock_light,
        rock_dark=scene.rock_dark,
        water_attenuation_per_m=look.attenuation_per_m,
        haze=look.haze_srgb,
        line_colours=(look.line_srgb,),
        line_width_px_at_960=(look.line_width_px_at_960,) * 2,
        line_brightness=(1.0, 1.0),
        stalactites=scene.stalactites,
        columns=scene.columns,
        flowstone=scene.flowstone,
        speleothem_colour=scene.speleothem_colour,
    )
