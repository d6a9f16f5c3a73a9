"""`clvit synth`: render the synthetic three-cave dataset (a stand-in for the paper's data)."""

from __future__ import annotations

import json

EXAMPLES = """examples:
  clvit synth data --per-site 200 --challenge 50 --preview
  clvit synth small --sites florida,spain --per-site 20 --size 320x180 --seed 3 --json
"""


def add_commands(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="render a synthetic cave dataset (florida/mexico/spain styles, CL-Challenge set)",
        description="Render frames of underwater caves lit by a robot's lamp, with a caveline in each, "
        "into OUT/<site>/images/*.jpg, OUT/<site>/masks/*.png (255 = caveline) and OUT/<site>/lines.jsonl "
        "(ground-truth polyline, width, markers, challenge condition). The real data of the paper is not "
        "public: these frames are a procedural stand-in, deterministic per --seed.",
        epilog=EXAMPLES,
        formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
    )
    p.add_argument("out", metavar="OUT", help="output folder (created; frames of an earlier run are replaced)")
    p.add_argument("--sites", default="florida,mexico,spain",
                   help="comma-separated site styles: florida, mexico, spain (default: all three)")
    p.add_argument("--per-site", type=int, default=50, metavar="N", help="frames per site (default: 50)")
    p.add_argument("--challenge", type=int, default=0, metavar="N",
                   help="also render N CL-Challenge frames into OUT/challenge (default: 0)")
    p.add_argument("--size", default="960x540", metavar="WxH", help="frame size in px (default: 960x540)")
    p.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives identical files (default: 0)")
    p.add_argument("--preview", action="store_true", help="also save OUT/preview.png, a contact sheet per site")
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of a sentence")
    p.set_defaults(handler=run_synth)


def run_synth(args) -> int:
    from ..data.synth import parse_sites, write_dataset
    from ..io import parse_size

    summary = write_dataset(args.out, sites=parse_sites(args.sites), per_site=args.per_site,
                            challenge=args.challenge, size=parse_size(args.size), seed=args.seed,
                            preview=args.preview, progress=True)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        counts = ", ".join(f"{n} {site}" for site, n in summary["counts"].items())
        line = (f"wrote {summary['frames']} frames ({counts}) at {summary['size'][0]}x{summary['size'][1]} "
                f"to {summary['out']} in {summary['seconds']:.1f} s ({summary['frames_per_second']} frames/s)")
        if summary["preview"]:
            line += f"; contact sheet: {summary['preview']}"
        print(line)
    return 0
