"""`clvit experiment NAME`: the paper's experiments with the simulated expert (clvit/experiments/)."""

from __future__ import annotations

import json
import sys

from ..train.config import TrainConfig
from ._common import (
    add_config_arguments,
    comma_list,
    config_from_args,
    int_at_least,
    number_between,
    positive_int,
    report,
    size_arg,
    work_output,
)

# The TrainConfig settings table1 passes to every phase's training.
TRAIN_OPTIONS = ("epochs", "batch", "seed")
# The TrainConfig settings generalise's training takes from the command line, beyond its own flags.
GENERALISE_OPTIONS = ("max_steps", "pretrained", "augment", "lambda_thin", "lr", "unseen_rope")


def add_command(sub) -> None:
    exp = sub.add_parser(
        "experiment",
        help="reproduce the paper's experiments (Table I)",
        description="Experiments from the paper, with the simulated expert.",
    )
    exp_sub = exp.add_subparsers(dest="experiment_command", metavar="NAME")
    exp.set_defaults(handler=lambda args: (exp.print_help(), 2)[1])
    p = exp_sub.add_parser(
        "table1",
        help="weak supervision, three leave-one-out cases (Table I)",
        description="For each leave-one-out case (florida+spain->mexico, florida+mexico->spain, "
        "spain+mexico->florida) and each model: run the labelling loop on the held-out site "
        "with the simulated expert and measure IoU/F1 of each phase's model on it. Writes "
        "OUT/table1.md and OUT/table1.json. Resumes finished cases.",
    )
    p.add_argument("--data", required=True, metavar="ROOT", help="dataset with florida/, mexico/, spain/ sites")
    p.add_argument(
        "--models",
        type=comma_list("model", "clvit-light,unet"),
        default=["clvit-light"],
        help="comma-separated model names (default clvit-light)",
    )
    p.add_argument("--phases", type=positive_int, default=3, help="training phases (default 3)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for table1.md, table1.json and the projects")
    p.add_argument(
        "--size", type=size_arg, default=None, metavar="WxH", help="model input size (default 960x540, reduced 128x72)"
    )
    p.add_argument(
        "--budget-per-phase",
        type=int_at_least(0),
        default=None,
        metavar="N",
        help="hand labels per phase before the last (default: 8%% of the frames)",
    )
    p.add_argument(
        "--cases",
        type=comma_list("test site", "mexico,spain"),
        default=None,
        help="subset of test sites, e.g. mexico,spain",
    )
    p.add_argument(
        "--accept-iou", type=number_between(0, 1), default=0.5, help="simulated expert's IoU to accept (default 0.5)"
    )
    p.add_argument(
        "--auto-error",
        type=number_between(0, 1),
        default=None,
        metavar="SHARE",
        help="also let the confidence score decide clear cases after a spot check (see 'weak run')",
    )
    add_config_arguments(
        p, TrainConfig, only=TRAIN_OPTIONS, help={"epochs": "training epochs per phase (default 20, reduced 8)"}
    )
    p.add_argument(
        "--reduced",
        action="store_true",
        help="small setting for a 2-core CPU (< 1 h): small size, few epochs, subsampled sites",
    )
    p.add_argument("--json", action="store_true", help="print table1.json to stdout")
    p.set_defaults(handler=run_table1)
    add_generalise(exp_sub)


def run_table1(args) -> int:
    from ..experiments import table1

    with work_output(args):
        result = table1.table1(
            data=args.data,
            models=args.models,
            phases=args.phases,
            out=args.out,
            size=args.size,
            budget_per_phase=args.budget_per_phase,
            reduced=args.reduced,
            accept_iou=args.accept_iou,
            auto_error=args.auto_error,
            cases=args.cases,
            **config_from_args(args, TrainConfig, only=TRAIN_OPTIONS),
        )
    report(args, result, table1.table1_markdown(result))
    return 0


def add_generalise(exp_sub) -> None:
    from ..data.synth import FAMILIES
    from ..data.synth.frame import TRUTHS

    p = exp_sub.add_parser(
        "generalise",
        help="hold out whole families of rendered looks, train on the rest, test on them",
        description="Render the broad space without the held-out families (training and validation frames) and "
        "each family alone (test frames), train a model, and report IoU, tolerance F1 and the dominant line's "
        "angle and offset error per family next to the classic top-hat detector on the same frames. Writes "
        "OUT/generalise.json and OUT/generalise.md. Rendered data only. Families (clvit.data.synth.FAMILIES): "
        + ", ".join(FAMILIES)
        + ".",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the data, the run, generalise.json/md")
    p.add_argument("--families", default="tannic,thin_white,open_water", help="comma-separated held-out families")
    p.add_argument("--model", default="clvit-light", help="registry name (see 'clvit models')")
    p.add_argument("--size", default="320x180", metavar="WxH", help="render and training size (default 320x180)")
    p.add_argument("--train-frames", type=int, default=300, metavar="N", help="training frames (default 300)")
    p.add_argument(
        "--val-frames",
        type=int,
        default=30,
        metavar="N",
        help="validation frames, from the training space: they pick the best epoch (default 30)",
    )
    p.add_argument("--test-frames", type=int, default=30, metavar="N", help="frames per held-out family")
    p.add_argument(
        "--presets",
        type=int,
        default=0,
        metavar="N",
        help="also train on N frames of each site style (florida, mexico, spain) and score N fresh ones (default 0)",
    )
    p.add_argument("--epochs", type=int, default=8, help="training epochs (default 8)")
    p.add_argument("--minutes", type=float, default=None, help="training time budget")
    p.add_argument("--batch", type=int, default=8, help="images per step (default 8)")
    p.add_argument("--seed", type=int, default=0, help="rendering and training seed (default 0)")
    p.add_argument(
        "--truth",
        choices=TRUTHS,
        default="rope",
        help="what the masks mark: the whole rope, or only what a person can see of it, as the labelling "
        "loop's expert judges (clvit synth --truth; seen renders each frame twice) (default rope)",
    )
    add_config_arguments(p, TrainConfig, only=GENERALISE_OPTIONS)
    p.add_argument("--weights", default=None, metavar="CKPT", help="score this checkpoint instead of training one")
    p.add_argument("--json", action="store_true", help="print generalise.json to stdout")
    p.set_defaults(handler=run_generalise)


def run_generalise(args) -> int:
    from ..experiments.generalise import generalise, generalise_markdown
    from ..io import parse_size

    result = generalise(
        args.out,
        families=[f.strip() for f in args.families.split(",") if f.strip()],
        model=args.model,
        size=parse_size(args.size),
        train_frames=args.train_frames,
        val_frames=args.val_frames,
        test_frames=args.test_frames,
        epochs=args.epochs,
        minutes=args.minutes,
        batch=args.batch,
        seed=args.seed,
        weights=args.weights,
        presets=args.presets,
        train_options=config_from_args(args, TrainConfig, only=GENERALISE_OPTIONS),
        truth=args.truth,
        progress=not args.json,
    )
    sys.stdout.write((json.dumps(result, indent=2) if args.json else generalise_markdown(result)).rstrip("\n") + "\n")
    return 0
