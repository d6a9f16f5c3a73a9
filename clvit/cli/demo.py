"""`clvit demo`."""

from __future__ import annotations

import json


def add_commands(sub) -> None:
    p = sub.add_parser(
        "demo", help="render data, train CL-ViT light on two caves, test on the third, write a report",
        description="The main job end to end on a CPU in about 10 minutes: renders a synthetic "
        "three-cave dataset, trains clvit-light from scratch on two caves, evaluates on the held-out "
        "cave against an untrained model and a classic threshold, and writes DIR/report.md with "
        "overlay pictures.",
    )
    p.add_argument("--out", default="demo-out", help="output folder (default demo-out)")
    p.add_argument("--minutes", type=float, default=8.0, help="training time budget (default 8)")
    p.add_argument("--per-site", type=int, default=80, help="frames rendered per site (default 80)")
    p.add_argument("--size", default="320x180", help="render and training size WxH (default 320x180)")
    p.add_argument("--held-out", default="mexico", help="the test cave (default mexico)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(handler=run)


def run(args) -> int:
    from ..demo import run_demo
    from ..io import parse_size

    summary = run_demo(args.out, minutes=args.minutes, per_site=args.per_site, size=parse_size(args.size),
                       held_out=args.held_out, seed=args.seed, progress=not args.json)
    if args.json:
        print(json.dumps(summary, indent=2))
    return 0
