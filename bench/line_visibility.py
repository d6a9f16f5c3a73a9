"""Which held-out frames can a detector trace at all? Per family, the frames binned by how visible
their line is (`clvit.data.synth.line_contrast`, sRGB levels), and per bin how many a checkpoint
traces (tolerance F1 >= 0.8 at 2 px: what the simulated expert accepts with
`--accept-tolerance-f1 0.8`). The frames are bench/weak_from_shipped.py's pools (same seed, size
and count), so the table says where that loop's hand labels go.

    OMP_NUM_THREADS=1 .venv/bin/python bench/line_visibility.py --frames 60 [--weights CKPT] [--json]

Rendered data only.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from clvit.checkpoint import read_meta  # noqa: E402
from clvit.data.synth import FAMILIES, BroadSpace, frame_rng, line_contrast, render_frame  # noqa: E402
from clvit.inference import Predictor  # noqa: E402
from clvit.metrics import SegmentationScores  # noqa: E402
from clvit.shipped import SHIPPED_WEIGHTS  # noqa: E402

BINS = (0, 4, 8, 16, 32, 64, 256)  # sRGB levels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", default="tannic,thin_white,open_water")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--weights", default=None, help="checkpoint to score (default: the shipped one)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    weights = args.weights or SHIPPED_WEIGHTS
    meta = read_meta(weights)
    size = (meta.width, meta.height)
    predictor = Predictor.from_weights(weights, threads=1)
    space = BroadSpace()
    report = {"weights": str(weights), "frames": args.frames, "seed": args.seed, "bins": list(BINS), "families": {}}
    for family in args.families.split(","):
        only = space.only(FAMILIES[family])
        contrast, traced = [], []
        for i in range(args.frames):
            image, mask, _ = render_frame("broad", frame_rng(args.seed, family, i), size, space=only)
            contrast.append(line_contrast("broad", frame_rng(args.seed, family, i), size, space=only))
            scores = SegmentationScores(tolerance_px=2.0)
            scores.update(predictor.probabilities([image])[0] > meta.threshold, mask)
            traced.append(scores.result()["tolerance_f1"] >= 0.8)
        contrast, traced = np.asarray(contrast), np.asarray(traced)
        rows = []
        for lo, hi in zip(BINS, BINS[1:], strict=False):
            inside = (contrast >= lo) & (contrast < hi)
            rows.append({"levels": [lo, hi], "frames": int(inside.sum()), "traced": int(traced[inside].sum())})
        report["families"][family] = {"bins": rows, "traced": int(traced.sum())}
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"{weights}: frames traced (tolerance F1 >= 0.8) / frames, by the line's contrast in sRGB levels")
    print("family".ljust(12) + "".join(f"{lo}-{hi}".rjust(10) for lo, hi in zip(BINS, BINS[1:], strict=False)))
    for family, r in report["families"].items():
        print(family.ljust(12) + "".join(f"{b['traced']}/{b['frames']}".rjust(10) for b in r["bins"]))


if __name__ == "__main__":
    main()
