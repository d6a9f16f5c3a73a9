"""The labelling loop from the shipped checkpoint on looks it never saw: how many hand labels does a
new "cave" (a held-out family of the broad renderer) need before every frame is labelled?

For each family: render N frames of that family alone (a seed no training used), make a project
whose phase 1 is the shipped checkpoint (`clvit weak init --start shipped`; this script's `--start
CKPT` takes another), and run the loop with the simulated expert for 3 phases (`clvit weak run
--oracle`: accept at IoU 0.5 against the rendered truth, 8 % hand labels per phase or
`--budget-per-phase N`, the last phase hand-labels every frame still rejected). With `--truth
seen` the pool is rendered with masks of only what can be seen of the rope (`clvit synth --truth
seen`), and the expert judges as a person would: recall against what can be seen, precision
against the whole rope. `--train-seed N` draws the loop's training again (phase 1 is the start's
own prediction and stays the same): a second draw moved a 60-frame pool by up to four hand
labels (BENCHMARKS.md, "Run again").
Prints and writes OUT/summary.json: per family the hand share, the labels per phase, the seconds,
and how visible the lines are (`clvit.data.synth.line_contrast`: frames under 4 and 8 sRGB levels,
where the starts so far traced almost nothing, so they end hand-labelled: a floor under the share).

    OMP_NUM_THREADS=1 .venv/bin/python bench/weak_from_shipped.py --out /tmp/wfs --frames 60 --epochs 4

Rendered data only.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from clvit.checkpoint import read_meta  # noqa: E402
from clvit.cli import main as clvit  # noqa: E402
from clvit.data.synth import FAMILIES, BroadSpace, frame_rng, line_contrast, write_dataset  # noqa: E402
from clvit.io import write_json  # noqa: E402
from clvit.shipped import SHIPPED_WEIGHTS  # noqa: E402
from clvit.weak.project import Project  # noqa: E402
from clvit.weak.report import project_status  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--families", default="tannic,thin_white,open_water")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--epochs", type=int, default=4, help="training epochs per phase (phases 2 and 3)")
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--lr", default=None, help="learning rate of phases 2 and 3 (default: the recipe's)")
    ap.add_argument(
        "--augment", default=None, help="augmentation of phases 2 and 3: strong | basic (default: the recipe's)"
    )
    ap.add_argument(
        "--budget-per-phase", default=None, help="hand labels per phase before the last (default: 8 %% of the frames)"
    )
    ap.add_argument("--accept-iou", default="0.5", help="the simulated expert accepts at this IoU (default 0.5)")
    ap.add_argument("--accept-tolerance-f1", default=None, help="instead: accept at this tolerance F1 (2 px)")
    ap.add_argument(
        "--seed-frames",
        type=int,
        default=0,
        help="also keep N frames of the start's own training space (broad, without the families) as seed data",
    )
    ap.add_argument(
        "--train-seed", type=int, default=0, help="seed of the loop's training (clvit weak run --seed; default 0)"
    )
    ap.add_argument("--start", default=None, help="phase 1's checkpoint instead of the shipped one")
    ap.add_argument(
        "--truth",
        choices=("rope", "seen"),
        default="rope",
        help="what the simulated expert holds true: the whole rope, or what can be seen of it (clvit synth --truth)",
    )
    args = ap.parse_args()
    out = Path(args.out)
    start = args.start or SHIPPED_WEIGHTS
    meta = read_meta(start)
    summary = {
        "command": " ".join(os.sys.argv),
        "truth": args.truth,
        "load_average_1min_start": round(os.getloadavg()[0], 2),
    }
    space = BroadSpace()
    seed_args = []
    if args.seed_frames:
        seen = space.without(*(FAMILIES[f] for f in ("tannic", "thin_white", "open_water")))
        write_dataset(
            out / "seed",
            [],
            per_site=args.seed_frames,
            size=(meta.width, meta.height),
            seed=args.seed + 1,
            progress=False,
            spaces={"broad_seen": seen},
        )
        seed_args = ["--seed-data", str(out / "seed"), "--seed-sites", "broad_seen"]
    for family in args.families.split(","):
        t0 = time.perf_counter()
        data = out / "data"
        write_dataset(
            data,
            [],
            per_site=args.frames,
            size=(meta.width, meta.height),
            seed=args.seed,
            progress=False,
            spaces={family: space.only(FAMILIES[family])},
            truth=args.truth,
        )
        proj = out / f"proj-{family}"
        if not (proj / "project.db").exists():
            assert (
                clvit(
                    ["weak", "init", str(proj), "--pool", str(data / family / "images"), "--start", str(start)]
                    + [*seed_args, "--json"]
                )
                == 0
            )
        code = clvit(
            ["weak", "run", str(proj), "--oracle", str(data / family), "--phases", "3", "--epochs", str(args.epochs)]
            + ["--accept-iou", args.accept_iou, "--seed", str(args.train_seed), "--json"]
            + (["--lr", args.lr] if args.lr else [])
            + (["--augment", args.augment] if args.augment else [])
            + (["--budget-per-phase", args.budget_per_phase] if args.budget_per_phase else [])
            + (["--accept-tolerance-f1", args.accept_tolerance_f1] if args.accept_tolerance_f1 else [])
        )
        assert code == 0
        with Project.open(proj) as project:
            status = project_status(project)
            phases = project.phase_summary()
            evaluations = {k: v for k, v in project.config.items() if k.startswith("evaluation_phase")}
            hand = {int(f.name.rsplit("_", 1)[1]) for f in project.frames(status="hand_labelled")}
        contrast = [
            line_contrast(
                "broad", frame_rng(args.seed, family, i), (meta.width, meta.height), space=space.only(FAMILIES[family])
            )
            for i in range(args.frames)
        ]
        summary[family] = {
            "frames": args.frames,
            "line_contrast": {
                "median": float(np.median(contrast)),
                "under_4": int(sum(c < 4 for c in contrast)),
                "under_8": int(sum(c < 8 for c in contrast)),
                # where the hand labels went: frames whose line nobody can trace, and the rest
                "hand_under_8": sum(contrast[i] < 8 for i in hand),
                "hand_share_of_the_rest": sum(contrast[i] >= 8 for i in hand) / max(1, sum(c >= 8 for c in contrast)),
            },
            "phases": phases,
            "status": status,
            "evaluations": evaluations,
            "seconds": round(time.perf_counter() - t0, 1),
        }
        last = phases[-1]
        faint = summary[family]["line_contrast"]
        print(json.dumps({family: {"hand_share": round(last["hand_share"], 3), "labelled": last["labelled"], **faint}}))
    summary["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    write_json(out / "summary.json", summary)


if __name__ == "__main__":
    main()
