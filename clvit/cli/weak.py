"""`clvit weak ...` (the labelling loop), `clvit experiment table1`, and the review app's commands.

Each handler is a thin call into clvit.weak.loop / clvit.experiment; heavy imports happen inside.
"""

from __future__ import annotations

import json
import sys

_ORACLE_HELP = ("ground truth for the simulated expert: a folder of <frame name>.png masks, or a dataset "
                "site folder with masks/ (never shown to the model)")


def add_commands(sub) -> None:
    weak = sub.add_parser(
        "weak", help="adapt a detector to a new cave with few hand labels (labelling project)",
        description="The weakly supervised labelling loop (paper Sec. III-C.4): a model trained on seed sites "
        "predicts the new site's frames, an expert accepts good predictions as weak labels and hand-labels a "
        "few failures, the next phase trains on all of it. State lives in PROJ/project.db.",
        epilog="Typical: clvit weak init PROJ --pool frames/ --seed-data data --seed-sites florida,spain; "
        "clvit weak train PROJ; clvit weak predict PROJ; clvit review PROJ; clvit weak train PROJ; ...")
    weak_sub = weak.add_subparsers(dest="weak_command", metavar="STEP")
    weak.set_defaults(handler=lambda args: (weak.print_help(), 2)[1])

    p = weak_sub.add_parser("init", help="create a project over a folder of frames or a video",
                            description="Create a labelling project: copy the pool's frames (or extract every "
                            "K-th frame of a video) into PROJ/frames/ and set up PROJ/project.db.")
    p.add_argument("project", metavar="PROJ", help="project folder to create")
    p.add_argument("--pool", required=True, metavar="DIR|VIDEO", help="folder of unlabelled frames, or a video")
    p.add_argument("--every", type=int, default=1, metavar="K", help="keep every K-th frame (default 1)")
    p.add_argument("--seed-data", metavar="ROOT", help="labelled dataset (ROOT/<site>/images, masks) for phase 1")
    p.add_argument("--seed-sites", default="", metavar="A,B", help="seed sites in ROOT, e.g. florida,spain")
    p.add_argument("--site", help="name of the new site in exports (default: the pool folder's name)")
    p.add_argument("--model", default="clvit-light", help="detector to train (see 'clvit models')")
    p.add_argument("--size", default="320x180", metavar="WxH", help="model input size in px (default 320x180)")
    p.add_argument("--weak-weight", type=float, default=0.5,
                   help="loss weight of accepted weak labels; hand labels weigh 1.0 (default 0.5)")
    p.add_argument("--json", action="store_true", help="print the project summary as JSON")
    p.set_defaults(handler=_init)

    p = weak_sub.add_parser("train", help="train the next phase's model",
                            description="Train phase k+1 on the seed data + accepted weak labels (weighted "
                            "--weak-weight) + hand labels. A killed run resumes from its last checkpoint.")
    p.add_argument("project", metavar="PROJ")
    _train_flags(p)
    p.add_argument("--json", action="store_true", help="print the phase's training summary as JSON")
    p.set_defaults(handler=_train)

    p = weak_sub.add_parser("predict", help="predict every frame not yet labelled with the current model",
                            description="Run the current phase's model over every frame that is not accepted or "
                            "hand-labelled; store the mask, the dominant line and a confidence score per frame. "
                            "Frames already predicted in this phase are skipped, so a killed run carries on.")
    p.add_argument("project", metavar="PROJ")
    p.add_argument("--threads", type=int, default=None, help="CPU threads for inference")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_predict)

    p = weak_sub.add_parser("sort", help="simulated expert: accept good predictions, reject bad ones",
                            description="Judge every prediction awaiting a decision against ground truth the "
                            "model never saw: accept if IoU >= --accept-iou. With --auto-accept/--auto-reject, "
                            "confident predictions are decided by their score alone and only the middle band "
                            "reaches the expert; the output says how many looks that saved and at what error.")
    p.add_argument("project", metavar="PROJ")
    p.add_argument("--oracle", required=True, metavar="GT_DIR", help=_ORACLE_HELP)
    _sort_flags(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_sort)

    p = weak_sub.add_parser("annotate", help="simulated expert: hand-label N rejected frames",
                            description="Hand-label --budget rejected frames from ground truth, picking the "
                            "challenging ones where the model failed (lowest IoU first).")
    p.add_argument("project", metavar="PROJ")
    p.add_argument("--oracle", required=True, metavar="GT_DIR", help=_ORACLE_HELP)
    p.add_argument("--budget", type=int, required=True, metavar="N", help="number of frames to label by hand")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_annotate)

    p = weak_sub.add_parser("run", help="the whole loop with the simulated expert",
                            description="train -> predict -> sort -> annotate, --phases times; the last phase "
                            "hand-labels every frame still rejected, so every frame ends labelled. Resumes "
                            "where a killed run stopped.")
    p.add_argument("project", metavar="PROJ")
    p.add_argument("--oracle", required=True, metavar="GT_DIR", help=_ORACLE_HELP)
    p.add_argument("--phases", type=int, default=3, help="training phases (default 3, as in the paper)")
    p.add_argument("--budget-per-phase", type=int, default=None, metavar="N",
                   help="hand labels per phase before the last (default: 10%% of the frames)")
    _sort_flags(p)
    _train_flags(p)
    p.add_argument("--threads", type=int, default=None, help="CPU threads for inference")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_run)

    p = weak_sub.add_parser("status", help="per phase: accepted, rejected, hand-labelled, remaining",
                            description="What each phase did and where the project stands.")
    p.add_argument("project", metavar="PROJ")
    p.add_argument("--json", action="store_true", help="machine-readable (fields: README, weak supervision)")
    p.set_defaults(handler=_status)

    p = weak_sub.add_parser("export", help="write the labelled frames as a dataset",
                            description="Write OUT/<site>/images, OUT/<site>/masks and OUT/<site>/labels.jsonl "
                            "(one line per frame with its label's origin: weak phase k, hand, or import).")
    p.add_argument("project", metavar="PROJ")
    p.add_argument("out", metavar="OUT", help="output dataset root")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_export)

    add_review_commands(sub, weak_sub)

    exp = sub.add_parser("experiment", help="reproduce the paper's experiments (Table I)",
                         description="Experiments from the paper, with the simulated expert.")
    exp_sub = exp.add_subparsers(dest="experiment_command", metavar="NAME")
    exp.set_defaults(handler=lambda args: (exp.print_help(), 2)[1])
    p = exp_sub.add_parser("table1", help="weak supervision, three leave-one-out cases (Table I)",
                           description="For each leave-one-out case (florida+spain->mexico, florida+mexico->spain, "
                           "spain+mexico->florida) and each model: run the labelling loop on the held-out site "
                           "with the simulated expert and measure IoU/F1 of each phase's model on it. Writes "
                           "OUT/table1.md and OUT/table1.json. Resumes finished cases.")
    p.add_argument("--data", required=True, metavar="ROOT", help="dataset with florida/, mexico/, spain/ sites")
    p.add_argument("--models", default="clvit-light", help="comma-separated model names")
    p.add_argument("--phases", type=int, default=3)
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--size", default=None, metavar="WxH", help="model input size (default 960x540, reduced 96x64)")
    p.add_argument("--epochs", type=int, default=None, help="training epochs per phase")
    p.add_argument("--budget-per-phase", type=int, default=None, metavar="N")
    p.add_argument("--cases", default=None, help="subset of test sites, e.g. mexico,spain")
    p.add_argument("--accept-iou", type=float, default=0.5, help="simulated expert's IoU to accept (default 0.5)")
    p.add_argument("--auto-error", type=float, default=None, metavar="SHARE",
                   help="also let the confidence score decide clear cases after a spot check (see 'weak run')")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reduced", action="store_true",
                   help="small setting for a 2-core CPU (< 1 h): small size, few epochs, subsampled sites")
    p.add_argument("--json", action="store_true", help="print table1.json to stdout")
    p.set_defaults(handler=_table1)
    from .generalise import add_experiment_command
    add_experiment_command(exp_sub)


def add_review_commands(sub, weak_sub) -> None:
    """Commands of the review app and the annotation formats live in clvit/cli/review.py:
    its `add_review_commands(sub, weak_sub)` adds `clvit review` to `sub` and
    `clvit weak import` / `clvit weak export-cvat` to `weak_sub` (absent until it lands)."""
    import importlib

    try:
        review = importlib.import_module(f"{__package__}.review")
    except ModuleNotFoundError as e:
        if e.name != f"{__package__}.review":
            raise
        return
    review.add_review_commands(sub, weak_sub)


# -------------------------------------------------------------------- shared flags
def _train_flags(p) -> None:
    p.add_argument("--epochs", type=int, default=None, help="epochs per phase (default: the training default)")
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--recipe", default=None, help="training recipe (see 'clvit train --help')")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pretrained", default=None, metavar="PATH", help="initial weights (.safetensors)")
    p.add_argument("--weak-weight", type=float, default=None, help="override the project's weak-label weight")


def _sort_flags(p) -> None:
    p.add_argument("--accept-iou", type=float, default=0.5, help="IoU vs ground truth to accept (default 0.5)")
    p.add_argument("--auto-accept", type=float, default=None, metavar="SCORE",
                   help="accept without asking when the confidence score is >= SCORE")
    p.add_argument("--auto-reject", type=float, default=None, metavar="SCORE",
                   help="reject without asking when the confidence score is < SCORE")
    p.add_argument("--auto-error", type=float, default=None, metavar="SHARE",
                   help="the expert spot-checks --check-share of the predictions; thresholds fitted to those "
                   "verdicts (95%% bound on wrong automatic verdicts <= SHARE, e.g. 0.05) decide the clear cases")
    p.add_argument("--check-share", type=float, default=0.25, metavar="SHARE",
                   help="share of each phase's predictions the expert spot-checks with --auto-error (default 0.25)")
    p.add_argument("--expert", default="oracle", help="name recorded for the simulated expert's decisions")


def _train_overrides(args) -> dict:
    return {k: getattr(args, k) for k in ("epochs", "batch", "lr", "recipe", "seed", "pretrained", "weak_weight")
            if getattr(args, k, None) is not None}


def _work_output(args):
    """With --json, whatever the work prints (training's per-epoch lines) goes to stderr, so
    stdout holds only the JSON."""
    import contextlib

    return contextlib.redirect_stdout(sys.stderr) if getattr(args, "json", False) else contextlib.nullcontext()


def _is_rank0() -> bool:
    """False in the other processes of a torchrun run: only rank 0 prints (once, not N times)."""
    if "torch" not in sys.modules:  # no torch yet: no process group either
        return True
    from ..distributed import is_rank0

    return is_rank0()


def _print(args, obj, text: str) -> None:
    if not _is_rank0():
        return
    if getattr(args, "json", False):
        sys.stdout.write(json.dumps(obj, indent=2) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")


# -------------------------------------------------------------------- handlers
def _init(args) -> int:
    from ..io import parse_size
    from ..weak.project import Project

    project = Project.create(args.project, args.pool, every=args.every, seed_data=args.seed_data,
                             seed_sites=[s.strip() for s in args.seed_sites.split(",") if s.strip()],
                             model=args.model, size=parse_size(args.size), site=args.site,
                             weak_weight=args.weak_weight, progress=True)
    counts = project.status_counts()
    summary = {"project": str(project.root), "frames": counts["total"], **project.config}
    _print(args, summary, f"created {project.root}: {counts['total']} frames of site {summary['site']}; "
           f"next: clvit weak train {args.project}")
    return 0


def _train(args) -> int:
    from ..weak import loop
    from ..weak.project import Project

    with _work_output(args):
        result = loop.train_phase(Project.open(args.project), **_train_overrides(args))
    _print(args, result, f"phase {result['phase']}: trained on {result['samples']} samples "
           f"({result['seed_samples']} seed, {result['weak_samples']} weak, {result['hand_samples']} hand) "
           f"-> {result['checkpoint']}")
    return 0


def _predict(args) -> int:
    from ..weak import loop
    from ..weak.project import Project

    with _work_output(args):
        result = loop.predict_phase(Project.open(args.project), threads=args.threads)
    _print(args, result, f"phase {result['phase']}: predicted {result['predicted']} frames "
           f"({result['skipped']} already done); mean score {result['mean_score']:.3f}")
    return 0


def _sort(args) -> int:
    from ..weak import oracle
    from ..weak.project import Project

    result = oracle.sort_predictions(Project.open(args.project), args.oracle, accept_iou=args.accept_iou,
                                     auto_accept=args.auto_accept, auto_reject=args.auto_reject, by=args.expert,
                                     auto_error=args.auto_error, check_share=args.check_share)
    _print(args, result, oracle.format_sort(result))
    return 0


def _annotate(args) -> int:
    from ..weak import oracle
    from ..weak.project import Project

    result = oracle.annotate(Project.open(args.project), args.oracle, budget=args.budget)
    _print(args, result, f"hand-labelled {result['hand_labelled']} frames "
           f"({result['rejected_left']} rejected frames left)")
    return 0


def _run(args) -> int:
    from ..weak import loop
    from ..weak.project import Project

    with _work_output(args):
        result = loop.run_loop(Project.open(args.project), args.oracle, phases=args.phases,
                               budget_per_phase=args.budget_per_phase, accept_iou=args.accept_iou,
                               auto_accept=args.auto_accept, auto_reject=args.auto_reject, by=args.expert,
                               auto_error=args.auto_error, check_share=args.check_share, threads=args.threads,
                               **_train_overrides(args))
    _print(args, result, loop.format_status(result["status"]))
    return 0


def _status(args) -> int:
    from ..weak import loop
    from ..weak.project import Project

    status = loop.project_status(Project.open(args.project))
    _print(args, status, loop.format_status(status))
    return 0


def _export(args) -> int:
    from ..weak import loop
    from ..weak.project import Project

    result = loop.export_dataset(Project.open(args.project), args.out)
    _print(args, result, f"wrote {result['frames']} labelled frames ({result['weak']} weak, {result['hand']} hand) "
           f"to {result['site_dir']}")
    return 0


def _table1(args) -> int:
    from .. import experiment
    from ..io import parse_size

    with _work_output(args):
        result = experiment.table1(
            data=args.data, models=[m.strip() for m in args.models.split(",") if m.strip()], phases=args.phases,
            out=args.out, size=parse_size(args.size) if args.size else None, epochs=args.epochs,
            budget_per_phase=args.budget_per_phase, reduced=args.reduced, accept_iou=args.accept_iou,
            auto_error=args.auto_error, batch=args.batch, seed=args.seed,
            cases=[c.strip() for c in args.cases.split(",")] if args.cases else None)
    if not _is_rank0():
        return 0
    if args.json:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
    else:
        sys.stdout.write((experiment.table1_markdown(result)).rstrip("\n") + "\n")
    return 0
