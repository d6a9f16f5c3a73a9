"""Procedural stand-in for the paper's cave footage (the real Florida/Mexico/Spain frames are not public).

A frame is a cave lit only by the robot's lamp: rock with texture at several scales, a light cone
with fall-off, the passage receding into darkness, water colour cast and haze, backscatter, blur,
sensor noise and compression. Through it runs the caveline, carrying markers, possibly hidden in
part by what is in front of it. Two ways to draw frames:

    florida, mexico, spain  the paper's Fig. 3 site styles (narrow looks: one water, one rock,
                            one line colour and width range), and `challenge`, the CL-Challenge set
    broad                   every factor of `presets.Look` drawn per frame from wide ranges
                            (`presets.BroadSpace`): line diameter 0.5-8 px at 960 wide in six colours,
                            new, faded or dirty, twisted and fuzzy, sagging and wandering, with
                            junctions, T's and crossings, knots, loops, tie-offs, markers and reels;
                            seven scene types; four water casts and turbidity up to silt-outs; one or
                            two lamps; camera exposure, white balance, noise, blur, distortion,
                            vignetting, JPEG/video compression, interlacing, rolling shutter;
                            divers, bubbles, hoses and robots. Every factor goes into the metadata.

The mask is what the rope covers minus whatever covers it. Every frame has its own generator seeded
by (seed, site, index), so a frame does not depend on how many others are rendered, and the same
seed gives identical files.

    >>> image, mask, meta = render_frame("mexico", np.random.default_rng(0), size=(320, 180))
    >>> image.shape, mask.shape, meta["width_px"] >= 2
    ((180, 320, 3), (180, 320), True)
    >>> _, mask, meta = render_frame("broad", np.random.default_rng(0), (320, 180), line_colour="green")
    >>> meta["look"]["line_colour"]
    'green'

Speed: smooth fields (lamp cone, distance, water, camera gain) are computed at quarter resolution,
the line, markers and occluders touch only their own pixels; bench/synth_speed.py measures frames/s.
"""

import numpy as np  # noqa: F401 - the doctest above uses it

from .frame import STYLES, frame_rng, line_contrast, render_frame
from .line import MIN_LINE_PX
from .presets import (
    BROAD_SITE,
    CHALLENGE_CONDITIONS,
    CHALLENGE_SITE,
    FAMILIES,
    LINE_COLOURS,
    SCENES,
    SITE_STYLES,
    SITES,
    WATER_CASTS,
    BroadSpace,
    Family,
    Look,
    SiteStyle,
    sample_look,
)
from .writer import MAX_SIDE_PX, contact_sheet, parse_sites, write_dataset

__all__ = [
    "BROAD_SITE",
    "CHALLENGE_CONDITIONS",
    "CHALLENGE_SITE",
    "FAMILIES",
    "LINE_COLOURS",
    "MAX_SIDE_PX",
    "MIN_LINE_PX",
    "SCENES",
    "SITES",
    "SITE_STYLES",
    "STYLES",
    "WATER_CASTS",
    "BroadSpace",
    "Family",
    "Look",
    "SiteStyle",
    "contact_sheet",
    "frame_rng",
    "line_contrast",
    "parse_sites",
    "render_frame",
    "sample_look",
    "write_dataset",
]
