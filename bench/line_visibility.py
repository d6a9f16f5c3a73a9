"""Which held-out frames can a detector trace at all? Per family, the frames binned by how visible
their line is (`clvit.data.synth.line_contrast`, sRGB levels), and per bin how many a checkpoint
traces (tolerance F1 >= 0.8 at 2 px: what the simulated expert accepts with
`--accept-tolerance-f1 0.8`). The frames are bench/weak_from_shipped.py's pools (same seed, size
and count), so the table says where that loop's hand labels go, and the traced count is what the
loop's phase 1 accepts: a minute's proxy for a start, where the loop takes half an hour. With
`--truth seen` the frames are judged as that loop's expert judges them with `--truth seen`.
The JSON lists the frames not traced (index, contrast, tolerance F1); `--sheets DIR` draws them,
one contact sheet per family (DIR/<family>-missed.png: each frame beside its mask in magenta
over the truth in green, white where both), to look at what the model misses.

    OMP_NUM_THREADS=1 .venv/bin/python bench/line_visibility.py --frames 60 [--weights CKPT] [--truth seen] \
        [--json] [--sheets DIR]

Rendered data only.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from clvit.checkpoint import read_meta  # noqa: E402
from clvit.data.synth import FAMILIES, BroadSpace, frame_rng  # noqa: E402
from clvit.data.synth.frame import render_seen, render_twin  # noqa: E402
from clvit.experiments.demo import contact_sheet, overlay  # noqa: E402
from clvit.inference import Predictor  # noqa: E402
from clvit.io import write_image  # noqa: E402
from clvit.shipped import SHIPPED_WEIGHTS  # noqa: E402
from clvit.weak.expert import judge  # noqa: E402

BINS = (0, 4, 8, 16, 32, 64, 256)  # sRGB levels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", default="tannic,thin_white,open_water")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--weights", default=None, help="checkpoint to score (default: the shipped one)")
    ap.add_argument(
        "--truth", choices=("rope", "seen"), default="rope", help="judge against the whole rope, or as seen"
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--sheets", default=None, help="draw the frames not traced to DIR/<family>-missed.png")
    args = ap.parse_args()
    weights = args.weights or SHIPPED_WEIGHTS
    meta = read_meta(weights)
    size = (meta.width, meta.height)
    predictor = Predictor.from_weights(weights, threads=1)
    space = BroadSpace()
    report = {"weights": str(weights), "truth": args.truth, "frames": args.frames, "seed": args.seed}
    report.update(size=list(size), bins=list(BINS), families={})
    for family in args.families.split(","):
        only = space.only(FAMILIES[family])
        contrast, traced, missed, tiles = [], [], [], []
        for i in range(args.frames):
            rng = frame_rng(args.seed, family, i)
            if args.truth == "seen":
                _, image, rope, mask, meta_seen = render_seen("broad", rng, size, space=only)
                contrast.append(meta_seen["line_contrast"])  # from the same two renders
            else:  # the frame and its twin without ropes, once: what line_contrast renders
                twin = render_twin("broad", rng, size, space=only)
                image, mask, rope = twin.image, twin.rope, None
                contrast.append(twin.contrast)
            pred = predictor.probabilities([image])[0] > meta.threshold
            f1 = judge(pred, mask, rope)[1]
            traced.append(f1 >= 0.8)
            if not traced[-1]:
                missed.append({"frame": i, "contrast": round(float(contrast[-1]), 1), "tolerance_f1": round(f1, 3)})
                tiles.append(np.concatenate([image, overlay(image, pred, mask)], axis=1))
        if args.sheets and tiles:
            labels = [
                f"{family}_{m['frame']:05d}  F1 {m['tolerance_f1']:.2f}  {m['contrast']:g} levels" for m in missed
            ]
            write_image(f"{args.sheets}/{family}-missed.png", contact_sheet(tiles, 2, labels))
        contrast, traced = np.asarray(contrast), np.asarray(traced)
        rows = []
        for lo, hi in zip(BINS, BINS[1:], strict=False):
            inside = (contrast >= lo) & (contrast < hi)
            rows.append({"levels": [lo, hi], "frames": int(inside.sum()), "traced": int(traced[inside].sum())})
        report["families"][family] = {"bins": rows, "traced": int(traced.sum()), "missed": missed}
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"{weights}: frames traced (tolerance F1 >= 0.8) / frames, by the line's contrast in sRGB levels")
    print(
        "family".ljust(12)
        + "".join(f"{lo}-{hi}".rjust(10) for lo, hi in zip(BINS, BINS[1:], strict=False))
        + "all".rjust(10)
    )
    for family, r in report["families"].items():
        cells = [f"{b['traced']}/{b['frames']}" for b in r["bins"]] + [f"{r['traced']}/{args.frames}"]
        print(family.ljust(12) + "".join(c.rjust(10) for c in cells))


if __name__ == "__main__":
    main()
