"""`clvit train` and `clvit eval`."""

from __future__ import annotations

import json
import sys

from ._common import sites_arg


def add_commands(sub) -> None:
    p = sub.add_parser(
        "train", help="train a model (CL-ViT or a baseline) on dataset sites",
        description="Train any registered model with the one training loop. The run folder gets "
        "best/last .safetensors checkpoints, TensorBoard logs (tb/) and metrics.jsonl. "
        "A killed run continues with --resume.",
        epilog="example: clvit train --model clvit-light --data data --train-sites florida,spain "
        "--val-site mexico --out runs/light --epochs 20",
    )
    p.add_argument("--model", default="clvit-light", help="registry name (see 'clvit models'); default clvit-light")
    p.add_argument("--data", help="dataset root: ROOT/<site>/images and ROOT/<site>/masks")
    p.add_argument("--train-sites", type=sites_arg, default=["florida", "spain"], help="comma-separated (default florida,spain)")
    p.add_argument("--val-site", default="mexico", help="held-out site for validation and the best checkpoint ('' for none)")
    p.add_argument("--out", help="run folder (default runs/<model>)")
    p.add_argument("--resume", metavar="RUN", help="continue the killed or finished run in RUN (its config is reused)")
    p.add_argument("--recipe", choices=["cpu", "paper"], default="cpu",
                   help="cpu (default): AdamW + cosine at 320x180, trains from scratch on a CPU; "
                   "paper: RMSprop lr 1e-5 momentum 0.9 wd 1e-8 at 960x540, for pretrained backbones")
    p.add_argument("--size", help="training size WxH (default: the recipe's)")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, help="learning rate (default: the recipe's)")
    p.add_argument("--weight-decay", type=float)
    p.add_argument("--lambda-ce", type=float, default=1.0, help="weight of the cross-entropy loss (paper Eq. 3)")
    p.add_argument("--lambda-dice", type=float, default=1.0, help="weight of the Dice loss (paper Eq. 3)")
    p.add_argument("--pretrained", metavar="FILE", help="backbone weights (.safetensors) from a local file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=0, help="data-loading worker processes")
    p.add_argument("--max-minutes", type=float, help="stop (and save) after this many minutes of training")
    p.add_argument("--json", action="store_true", help="print the final metrics as JSON on stdout")
    p.set_defaults(handler=run_train)

    e = sub.add_parser(
        "eval", help="caveline IoU / F1 / tolerance-F1 of a checkpoint on dataset sites",
        description="Metrics for the caveline class at each image's own resolution: IoU, precision, "
        "recall and F1 over all pixels of a site, mean per-image IoU, and F1 with a 2 px tolerance.",
    )
    e.add_argument("--weights", required=True, help="checkpoint (.safetensors) or exported .onnx")
    e.add_argument("--data", required=True, help="dataset root")
    e.add_argument("--sites", type=sites_arg, required=True, help="comma-separated sites, e.g. mexico")
    e.add_argument("--runtime", choices=["torch", "onnx"], default="torch")
    e.add_argument("--threads", type=int)
    e.add_argument("--json", action="store_true", help="print the metrics as JSON")
    e.set_defaults(handler=run_eval)


def run_train(args) -> int:
    from ..errors import ClvitError
    from ..io import parse_size
    from ..train import TrainConfig, train

    if args.resume:
        cfg, resume = _config_of_run(args.resume), True
    else:
        if not args.data:
            raise ClvitError("train: --data ROOT is required (or --resume RUN)")
        cfg = TrainConfig(
            model=args.model, data=args.data, train_sites=args.train_sites, val_site=args.val_site or None,
            out=args.out or f"runs/{args.model}", recipe=args.recipe,
            size=parse_size(args.size) if args.size else None, epochs=args.epochs, batch=args.batch,
            lr=args.lr, weight_decay=args.weight_decay, lambda_ce=args.lambda_ce, lambda_dice=args.lambda_dice,
            pretrained=args.pretrained, seed=args.seed, workers=args.workers, max_minutes=args.max_minutes,
        )
        resume = False
    result = train(cfg, resume=resume)
    final = result.history[-1] if result.history else {}
    if args.json:
        print(json.dumps({"best": str(result.best), "last": str(result.last), **final}, indent=2))
    else:
        print(f"best checkpoint: {result.best}", file=sys.stderr)
    return 0


def _config_of_run(run: str):
    from dataclasses import fields
    from pathlib import Path

    from ..errors import ClvitError
    from ..train import TrainConfig

    path = Path(run) / "config.json"
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError:
        raise ClvitError(f"{path}: no such file; is {run} a run folder?") from None
    except ValueError as e:
        raise ClvitError(f"{path}: not valid JSON ({e})") from None
    known = {f.name for f in fields(TrainConfig)} - {"train_samples", "val_samples"}
    cfg = TrainConfig(**{k: v for k, v in saved.items() if k in known})
    cfg.size = tuple(cfg.size) if cfg.size else None
    cfg.out = str(run)
    return cfg


def run_eval(args) -> int:
    from ..evaluate import evaluate

    result = evaluate(args.weights, args.data, args.sites, runtime=args.runtime, threads=args.threads)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{result['model']} at {result['width']}x{result['height']} ({result['runtime']})")
    print(f"{'site':<12}{'images':>7}{'IoU':>8}{'P':>8}{'R':>8}{'F1':>8}{'mIoU':>8}{'tolF1':>8}")
    rows = list(result["sites"].items()) + ([("all", result["all"])] if "all" in result else [])
    for site, m in rows:
        print(f"{site:<12}{m['images']:>7}{m['iou']:>8.3f}{m['precision']:>8.3f}{m['recall']:>8.3f}"
              f"{m['f1']:>8.3f}{m['mean_iou']:>8.3f}{m['tolerance_f1']:>8.3f}")
    return 0
