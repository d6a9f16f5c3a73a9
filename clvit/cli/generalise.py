"""`clvit experiment generalise`: train on the broad renderer without some families, test on them."""

from __future__ import annotations

import json
import sys


def add_experiment_command(exp_sub) -> None:
    from ..data.synth import FAMILIES

    p = exp_sub.add_parser(
        "generalise", help="hold out whole families of rendered looks, train on the rest, test on them",
        description="Render the broad space without the held-out families (training and validation frames) and "
        "each family alone (test frames), train a model, and report IoU, tolerance F1 and the dominant line's "
        "angle and offset error per family next to the classic top-hat detector on the same frames. Writes "
        "OUT/generalise.json and OUT/generalise.md. Rendered data only. Families (clvit.data.synth.FAMILIES): "
        + ", ".join(FAMILIES) + ".")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--families", default="tannic,thin_white,open_water", help="comma-separated held-out families")
    p.add_argument("--model", default="clvit-light")
    p.add_argument("--size", default="320x180", metavar="WxH", help="render and training size (default 320x180)")
    p.add_argument("--train-frames", type=int, default=300, metavar="N")
    p.add_argument("--val-frames", type=int, default=30, metavar="N")
    p.add_argument("--test-frames", type=int, default=30, metavar="N", help="frames per held-out family")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--minutes", type=float, default=None, help="training time budget")
    p.add_argument("--max-steps", type=int, default=None, metavar="N", help="stop training after N optimiser steps")
    p.add_argument("--pretrained", default=None, metavar="FILE",
                   help="encoder weights (.safetensors), e.g. from 'python -m clvit.models.lite0_weights'")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights", default=None, metavar="CKPT", help="score this checkpoint instead of training one")
    p.add_argument("--json", action="store_true", help="print generalise.json to stdout")
    p.set_defaults(handler=_run)


def _run(args) -> int:
    from ..experiments.generalise import generalise, generalise_markdown
    from ..io import parse_size

    result = generalise(args.out, families=[f.strip() for f in args.families.split(",") if f.strip()],
                        model=args.model, size=parse_size(args.size), train_frames=args.train_frames,
                        val_frames=args.val_frames, test_frames=args.test_frames, epochs=args.epochs,
                        minutes=args.minutes, batch=args.batch, seed=args.seed, weights=args.weights,
                        train_options={k: v for k, v in (("max_steps", args.max_steps), ("pretrained", args.pretrained))
                                       if v is not None},
                        progress=not args.json)
    sys.stdout.write((json.dumps(result, indent=2) if args.json else generalise_markdown(result)).rstrip("\n") + "\n")
    return 0
