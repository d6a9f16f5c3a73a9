"""`clvit synth`: render the synthetic three-cave dataset (a stand-in for the paper's data)."""

from __future__ import annotations

import argparse

from ._common import int_at_least, positive_int, report, size_arg

DESCRIPTION = """\
Render frames of underwater caves lit by a robot's lamp, one caveline in each, into
  OUT/<site>/images/*.jpg    the frames
  OUT/<site>/masks/*.png     0 = background, 255 = caveline
  OUT/<site>/lines.jsonl     per frame: ground-truth polyline (px), width, markers, condition
Site styles after the paper's Fig. 3: florida (thin grey line), mexico (thick yellow line,
speleothems), spain (thick orange line); --challenge adds the CL-Challenge conditions;
--sites broad draws every factor of each frame (line, scene, water and light, camera,
distractors) from wide ranges and records them in lines.jsonl under "look".
--truth seen makes the masks mark only the rope a person can see (a stretch under 9 sRGB
levels of contrast is dropped, and so is all of a frame's rope when what is left adds up to
under 11 % of the frame's width) and keeps the whole rope in OUT/<site>/ropes/*.png: the
truth for a simulated expert (`clvit weak run --oracle OUT/<site>`), who then judges a
prediction as a person would.
The paper's real data is not public: these frames are a procedural stand-in, and the
same --seed gives byte-identical files.
"""

EXAMPLES = """examples:
  clvit synth data --per-site 200 --challenge 50 --preview
  clvit synth small --sites florida,spain --per-site 20 --size 320x180 --seed 3 --json
  clvit synth pool --sites broad --per-site 60 --size 320x180 --truth seen
"""


def add_command(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="render a synthetic cave dataset (florida/mexico/spain styles, CL-Challenge set)",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out", metavar="OUT", help="output folder (created; frames of an earlier run are replaced)")
    p.add_argument(
        "--sites",
        default="florida,mexico,spain",
        help="comma-separated site styles: florida, mexico, spain, or broad for the whole space "
        "(default: the three site styles)",
    )
    p.add_argument("--per-site", type=positive_int, default=50, metavar="N", help="frames per site (default: 50)")
    p.add_argument(
        "--challenge",
        type=int_at_least(0),
        default=0,
        metavar="N",
        help="also render N CL-Challenge frames into OUT/challenge (default: 0)",
    )
    p.add_argument(
        "--size", type=size_arg, default=(960, 540), metavar="WxH", help="frame size in px (default: 960x540)"
    )
    p.add_argument(
        "--seed", type=int_at_least(0), default=0, help="random seed; the same seed gives identical files (default: 0)"
    )
    p.add_argument(
        "--truth",
        choices=("rope", "seen"),
        default="rope",
        help="masks of the whole rope, or of what can be seen of it (twice the time; default: rope)",
    )
    p.add_argument("--preview", action="store_true", help="also save OUT/preview.png, a contact sheet per site")
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of a sentence")
    p.set_defaults(handler=run_synth)


def run_synth(args) -> int:
    from ..data.synth import parse_sites, write_dataset

    summary = write_dataset(
        args.out,
        sites=parse_sites(args.sites),
        per_site=args.per_site,
        challenge=args.challenge,
        size=args.size,
        seed=args.seed,
        preview=args.preview,
        progress=True,
        truth=args.truth,
    )
    counts = ", ".join(f"{n} {site}" for site, n in summary["counts"].items())
    line = (
        f"wrote {summary['frames']} frames ({counts}) at {summary['size'][0]}x{summary['size'][1]} "
        f"to {summary['out']} in {summary['seconds']:.1f} s ({summary['frames_per_second']} frames/s)"
    )
    if summary["preview"]:
        line += f"; contact sheet: {summary['preview']}"
    report(args, summary, line)
    return 0
