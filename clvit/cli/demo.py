"""`clvit demo`: render, train on two caves, test on the third, write a report."""

from __future__ import annotations

from ._common import int_at_least, number_between, positive_int, report, size_arg


def add_command(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="render data, train CL-ViT light on two caves, test on the third, write a report",
        description="The main job end to end on a CPU in about 10 minutes: renders a synthetic "
        "three-cave dataset, trains clvit-light from scratch on two caves, evaluates on the held-out "
        "cave against an untrained model and a classic threshold, and writes DIR/report.md with "
        "overlay pictures.",
    )
    p.add_argument("--out", default="demo-out", help="output folder (default demo-out)")
    p.add_argument("--minutes", type=number_between(0), default=8.0, help="training time budget (default 8)")
    p.add_argument("--per-site", type=positive_int, default=80, help="frames rendered per site (default 80)")
    p.add_argument(
        "--size", type=size_arg, default="320x180", metavar="WxH", help="render and training size WxH (default 320x180)"
    )
    p.add_argument("--held-out", default="mexico", help="the test cave (default mexico)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="rendering and training seed (default 0)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(handler=run)


def run(args) -> int:
    from ..experiments.demo import run_demo

    summary = run_demo(
        args.out,
        minutes=args.minutes,
        per_site=args.per_site,
        size=args.size,
        held_out=args.held_out,
        seed=args.seed,
        progress=not args.json,
    )
    report(args, summary)  # without --json the demo has said what it did as it went
    return 0
