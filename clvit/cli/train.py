"""`clvit train` and `clvit eval`."""

from __future__ import annotations

import argparse
import json
import sys

from ._common import sites_arg


# Flags of `clvit train` -> TrainConfig fields. Every flag defaults to None ("not given"), so
# that --config FILE values apply unless a flag is given explicitly; the defaults shown in
# --help are TrainConfig's.
TRAIN_FLAGS = {
    "model": "model", "data": "data", "train_sites": "train_sites", "val_site": "val_site", "out": "out",
    "recipe": "recipe", "size": "size", "epochs": "epochs", "batch": "batch", "lr": "lr",
    "weight_decay": "weight_decay", "lambda_ce": "lambda_ce", "lambda_dice": "lambda_dice",
    "threshold": "threshold", "pretrained": "pretrained", "init_weights": "init_weights", "seed": "seed",
    "model_kwargs": "model_kwargs", "workers": "workers", "device": "device", "amp": "amp",
    "compile": "compile", "sync_bn": "sync_bn", "max_minutes": "max_minutes", "max_steps": "max_steps",
    "save_every": "save_every_s",
}
FLAG_OF = {name: "--" + flag.replace("_", "-") for flag, name in TRAIN_FLAGS.items()}
# What a resumed run may change: how long and where it runs, not what it learns.
RESUME_CHANGES = ("epochs", "batch", "max_minutes", "max_steps", "workers", "device", "amp", "compile",
                  "sync_bn", "save_every_s")


def add_commands(sub) -> None:
    p = sub.add_parser(
        "train", help="train a model (CL-ViT or a baseline) on dataset sites",
        description="Train any registered model with the one training loop. The run folder gets\n"
        "best/last .safetensors checkpoints, config.yaml + config.json (the configuration used,\n"
        "clvit version, git commit), TensorBoard logs (tb/) and metrics.jsonl. A killed run\n"
        "continues with --resume. Settings come from --config FILE (YAML), overridden by the\n"
        "flags given. Runs unchanged on several GPUs or machines under torchrun\n"
        "(README, 'clvit train').",
        epilog="examples:\n"
        "  clvit train --model clvit-light --data data --train-sites florida,spain --val-site mexico "
        "--out runs/light --epochs 20\n"
        "  clvit train --config light.yaml --epochs 40\n"
        "  torchrun --nproc-per-node 4 -m clvit train --config light.yaml --recipe paper\n"
        "  clvit train --resume runs/light --epochs 30",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", metavar="FILE", help="YAML file of settings (TrainConfig field names; "
                   "a run's config.yaml works); flags given explicitly override it")
    p.add_argument("--print-config", action="store_true",
                   help="print the merged configuration as YAML and exit (to start a --config file)")
    p.add_argument("--model", help="registry name (see 'clvit models'); default clvit-light")
    p.add_argument("--data", help="dataset root: ROOT/<site>/images and ROOT/<site>/masks")
    p.add_argument("--train-sites", type=sites_arg, help="comma-separated (default florida,spain)")
    p.add_argument("--val-site", help="held-out site for validation and the best checkpoint "
                   "(default mexico; '' for none)")
    p.add_argument("--out", help="run folder (default runs/<model>)")
    p.add_argument("--resume", metavar="RUN", help="continue the killed or finished run in RUN (its config is "
                   f"reused; only {', '.join(FLAG_OF[f] for f in RESUME_CHANGES)} may change)")
    p.add_argument("--recipe", choices=["cpu", "paper"],
                   help="cpu (default): AdamW + cosine at 320x180, trains from scratch on a CPU; "
                   "paper: RMSprop lr 1e-5 momentum 0.9 wd 1e-8 at 960x540, for pretrained backbones")
    p.add_argument("--size", help="training size WxH (default: the recipe's)")
    p.add_argument("--epochs", type=int, help="default 20")
    p.add_argument("--batch", type=int, help="images per step and process (default 8; N processes step on N x batch)")
    p.add_argument("--lr", type=float, help="learning rate (default: the recipe's)")
    p.add_argument("--weight-decay", type=float, help="default: the recipe's")
    p.add_argument("--lambda-ce", type=float, help="weight of the cross-entropy loss (paper Eq. 3; default 1)")
    p.add_argument("--lambda-dice", type=float, help="weight of the Dice loss (paper Eq. 3; default 1)")
    p.add_argument("--threshold", type=float, help="caveline probability threshold for metrics and "
                   "the checkpoint (default 0.5)")
    p.add_argument("--pretrained", metavar="FILE", help="backbone weights (.safetensors) from a local file")
    p.add_argument("--init-weights", metavar="FILE", help="start from a whole clvit checkpoint (.safetensors)")
    p.add_argument("--model-kwargs", metavar="JSON", help='model constructor arguments, e.g. \'{"decoder_features": 128}\'')
    p.add_argument("--seed", type=int, help="default 0")
    p.add_argument("--device", help="auto (default: CUDA, then MPS, then CPU) | cpu | cuda | mps")
    p.add_argument("--amp", choices=["auto", "bf16", "fp16", "off"],
                   help="mixed precision: auto (default; bf16 on GPUs that have it, else fp16 with loss "
                   "scaling; off on CPU/MPS) | bf16 | fp16 (CUDA only) | off")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction,
                   help="torch.compile the model (slow first steps, then faster; default off)")
    p.add_argument("--sync-bn", action=argparse.BooleanOptionalAction,
                   help="synchronise batch norm across GPUs in multi-process runs (default on)")
    p.add_argument("--workers", type=int, help="data-loading worker processes per training process "
                   "(default: 0 on the CPU, up to 8 on a GPU)")
    p.add_argument("--max-minutes", type=float, help="stop (and save) after this many minutes of training")
    p.add_argument("--max-steps", type=int, help="stop (and save) after this many optimiser steps in total")
    p.add_argument("--save-every", type=float, metavar="SECONDS", help="save the training state this often "
                   "(default 60; always at the end of an epoch)")
    p.add_argument("--json", action="store_true", help="print the final metrics as one JSON document on stdout "
                   "(per-epoch records go to stderr with the progress bars, and to RUN/metrics.jsonl)")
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
    from .. import distributed
    from ..train import train

    cfg, resume = train_config_of_args(args)
    if args.print_config:
        from ..config import config_record, to_yaml

        if distributed.is_rank0():
            sys.stdout.write(to_yaml(config_record(cfg)))
        return 0
    result = train(cfg, resume=resume)
    if not distributed.is_rank0():  # one report per run, not one per process
        return 0
    final = result.history[-1] if result.history else {}
    if args.json:
        world = distributed.env_ranks()[0]
        print(json.dumps({"best": str(result.best), "last": str(result.last), "world_size": world, **final}, indent=2))
    else:
        print(f"best checkpoint: {result.best}", file=sys.stderr)
    return 0


def explicit_flags(args) -> dict:
    """TrainConfig values of the flags given on the command line (those not None)."""
    from ..errors import ClvitError
    from ..io import parse_size

    values = {}
    for flag, name in TRAIN_FLAGS.items():
        value = getattr(args, flag, None)
        if value is None:
            continue
        if flag == "size":
            value = parse_size(value)
        elif flag == "val_site":
            value = value or None
        elif flag == "model_kwargs":
            try:
                value = json.loads(value)
            except (ValueError, RecursionError) as e:
                raise ClvitError(f"--model-kwargs {value[:80]!r}: not JSON ({str(e)[:100] or 'nested too deeply'})") from None
            if not isinstance(value, dict):
                raise ClvitError(f"--model-kwargs {args.model_kwargs!r}: expected a JSON object, e.g. '{{\"n_maps\": 16}}'")
        values[name] = value
    return values


def train_config_of_args(args):
    """(TrainConfig, resume) from the flags: defaults < --config FILE < flags given; with
    --resume RUN, the run's own config with the few settings a resumed run may change."""
    from dataclasses import replace

    from ..config import load_config
    from ..errors import ClvitError
    from ..train import TrainConfig

    given = explicit_flags(args)
    if args.resume:
        if args.config:
            raise ClvitError("--config and --resume: a resumed run keeps its own configuration "
                             f"({args.resume}/config.json); give only the settings to change as flags")
        cfg = _config_of_run(args.resume)
        fixed = sorted(k for k, v in given.items() if k not in RESUME_CHANGES and v != getattr(cfg, k))
        if fixed:
            flags = ", ".join(FLAG_OF[k] for k in fixed)
            raise ClvitError(f"--resume {args.resume}: {flags} cannot change in a resumed run "
                             "(start a new run with another --out instead)")
        return replace(cfg, **given), True
    values = {**(load_config(args.config) if args.config else {}), **given}
    if not values.get("data"):
        raise ClvitError("train: --data ROOT is required (or data: in --config FILE, or --resume RUN)")
    values.setdefault("out", f"runs/{values.get('model', TrainConfig.model)}")
    return TrainConfig(**values), False


def _config_of_run(run: str):
    """The TrainConfig a run folder was trained with (its config.json, else config.yaml)."""
    from pathlib import Path

    from ..config import load_config
    from ..errors import ClvitError
    from ..train import TrainConfig

    folder = Path(run)
    path = next((p for p in (folder / "config.json", folder / "config.yaml") if p.is_file()), None)
    if path is None:
        raise ClvitError(f"{folder / 'config.json'}: no such file; is {run} a run folder?")
    cfg = TrainConfig(**load_config(path))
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
