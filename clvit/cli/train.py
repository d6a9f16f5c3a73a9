"""`clvit train`: the flags are TrainConfig's fields (clvit/train/config.py), made by _common."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from ..errors import ClvitError
from ..train.config import RESUME_MAY_CHANGE, TrainConfig, config_record, load_config, to_yaml
from ._common import add_config_arguments, config_from_args, flag_of, is_rank0, report

# Python-only settings: no flag.
NOT_FLAGS = ("progress",)


def add_command(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train a model (CL-ViT or a baseline) on dataset sites",
        description="Train any registered model with the one training loop. The run folder gets\n"
        "best/last .safetensors checkpoints, config.yaml + config.json (the configuration used,\n"
        "clvit version, git commit), TensorBoard logs (tb/) and metrics.jsonl. A killed run\n"
        "continues with --resume. Settings come from --config FILE (YAML), overridden by the\n"
        "flags given. Runs unchanged on several GPUs or machines under torchrun\n"
        "(docs/training.md, 'Several GPUs, several machines').",
        epilog="examples:\n"
        "  clvit train --model clvit-light --data data --train-sites florida,spain --val-site mexico "
        "--out runs/light --epochs 20\n"
        "  clvit train --config light.yaml --epochs 40\n"
        "  torchrun --nproc-per-node 4 -m clvit train --config light.yaml --recipe paper\n"
        "  clvit train --resume runs/light --epochs 30",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="YAML file of settings (TrainConfig field names; "
        "a run's config.yaml works); flags given explicitly override it",
    )
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the merged configuration as YAML and exit (to start a --config file)",
    )
    p.add_argument(
        "--resume",
        metavar="RUN",
        help="continue the killed or finished run in RUN (its config is "
        f"reused; only {', '.join(flag_of(TrainConfig, f) for f in RESUME_MAY_CHANGE)} may change)",
    )
    add_config_arguments(p, TrainConfig, exclude=NOT_FLAGS)
    p.add_argument(
        "--json",
        action="store_true",
        help="print the final metrics as one JSON document on stdout "
        "(per-epoch records go to stderr with the progress bars, and to RUN/metrics.jsonl)",
    )
    p.set_defaults(handler=run_train)


def run_train(args) -> int:
    from ..train import train

    cfg, resume = train_config_of_args(args)
    if args.print_config:
        if is_rank0():
            sys.stdout.write(to_yaml(config_record(cfg)))
        return 0
    result = train(cfg, resume=resume)
    final = result.history[-1] if result.history else {}
    from .. import distributed

    report(
        args, {"best": str(result.best), "last": str(result.last), "world_size": distributed.env_ranks()[0], **final}
    )
    if not args.json and is_rank0():
        print(f"best checkpoint: {result.best}", file=sys.stderr)
    return 0


def train_config_of_args(args) -> tuple[TrainConfig, bool]:
    """(TrainConfig, resume) from the flags: defaults < --config FILE < flags given; with
    --resume RUN, the run's own config with the few settings a resumed run may change."""
    given = config_from_args(args, TrainConfig, exclude=NOT_FLAGS)
    if args.resume:
        if args.config:
            raise ClvitError(
                "--config and --resume: a resumed run keeps its own configuration "
                f"({args.resume}/config.json); give only the settings to change as flags"
            )
        cfg = config_of_run(args.resume)
        fixed = sorted(k for k, v in given.items() if k not in RESUME_MAY_CHANGE and v != getattr(cfg, k))
        if fixed:
            flags = ", ".join(flag_of(TrainConfig, k) for k in fixed)
            raise ClvitError(
                f"--resume {args.resume}: {flags} cannot change in a resumed run "
                "(start a new run with another --out instead)"
            )
        return replace(cfg, **given), True
    values = {**(load_config(args.config) if args.config else {}), **given}
    if not values.get("data"):
        raise ClvitError("train: --data ROOT is required (or data: in --config FILE, or --resume RUN)")
    values.setdefault("out", f"runs/{values.get('model', TrainConfig.model)}")
    return TrainConfig(**values), False


def config_of_run(run: str | Path) -> TrainConfig:
    """The TrainConfig a run folder was trained with (its config.json, else config.yaml)."""
    folder = Path(run)
    path = next((p for p in (folder / "config.json", folder / "config.yaml") if p.is_file()), None)
    if path is None:
        raise ClvitError(f"{folder / 'config.json'}: no such file; is {run} a run folder?")
    return replace(TrainConfig(**load_config(path)), out=str(run))
