"""`clvit weak ...`: the labelling loop, step by step (init, train, predict, sort, annotate,
run, status, export) and the annotation formats (import, export-cvat). Each handler is a thin
call into clvit.weak; the training flags are TrainConfig's (made by _common).
"""

from __future__ import annotations

from ..train.config import TrainConfig
from ._common import (
    add_config_arguments,
    add_runtime_arguments,
    comma_list,
    config_from_args,
    int_at_least,
    number_between,
    positive_int,
    report,
    size_arg,
    work_output,
)
from .review import default_expert

# The TrainConfig settings a phase's training takes from the command line; the project decides
# the rest (model, size, out, initial weights).
TRAIN_OPTIONS = ("epochs", "batch", "lr", "recipe", "augment", "seed", "pretrained")

_PROJECT_HELP = "labelling project folder (made by 'clvit weak init')"
_JSON_HELP = "print the result as JSON (fields: docs/weak-supervision.md, JSON fields)"
_ORACLE_HELP = (
    "ground truth for the simulated expert: a folder of <frame name>.png masks, or a dataset "
    "site folder with masks/ (never shown to the model); a site made by 'clvit synth --truth seen' "
    "also holds ropes/, and the expert then judges precision against the whole rope"
)


def add_command(sub) -> None:
    weak = sub.add_parser(
        "weak",
        help="adapt a detector to a new cave with few hand labels (labelling project)",
        description="The weakly supervised labelling loop (paper Sec. III-C.4): a model trained on seed sites "
        "predicts the new site's frames, an expert accepts good predictions as weak labels and hand-labels a "
        "few failures, the next phase trains on all of it. State lives in PROJ/project.db.",
        epilog="Typical: clvit weak init PROJ --pool frames/ --seed-data data --seed-sites florida,spain; "
        "clvit weak train PROJ; clvit weak predict PROJ; clvit review PROJ; clvit weak train PROJ; ...",
    )
    weak_sub = weak.add_subparsers(dest="weak_command", metavar="STEP")
    weak.set_defaults(handler=lambda args: (weak.print_help(), 2)[1])

    p = weak_sub.add_parser(
        "init",
        help="create a project over a folder of frames or a video",
        description="Create a labelling project: copy the pool's frames (or extract every "
        "K-th frame of a video) into PROJ/frames/ and set up PROJ/project.db.",
    )
    p.add_argument("project", metavar="PROJ", help="project folder to create")
    p.add_argument("--pool", required=True, metavar="DIR|VIDEO", help="folder of unlabelled frames, or a video")
    p.add_argument("--every", type=positive_int, default=1, metavar="K", help="keep every K-th frame (default 1)")
    p.add_argument("--seed-data", metavar="ROOT", help="labelled dataset (ROOT/<site>/images, masks) for phase 1")
    p.add_argument(
        "--seed-sites",
        type=comma_list("site"),
        default=[],
        metavar="A,B",
        help="seed sites in ROOT, e.g. florida,spain",
    )
    p.add_argument("--site", help="name of the new site in exports (default: the pool folder's name)")
    p.add_argument(
        "--start",
        metavar="CKPT|shipped|none",
        default=None,
        help="phase 1's model, so 'clvit weak predict' runs at once and phase 2 trains from it: a checkpoint, "
        "'shipped' (clvit's own, trained on rendered caves only) or 'none' (phase 1 trains on --seed-data) "
        "(default: none with --seed-data, else shipped)",
    )
    p.add_argument(
        "--model", default=None, help="detector to train (see 'clvit models'; default: the start's, or clvit-light)"
    )
    p.add_argument(
        "--size",
        type=size_arg,
        default=None,
        metavar="WxH",
        help="model input size in px (default: the start's, or 320x180)",
    )
    p.add_argument(
        "--weak-weight",
        type=number_between(0),
        default=0.5,
        help="loss weight of accepted weak labels; hand labels weigh 1.0 (default 0.5)",
    )
    p.add_argument("--json", action="store_true", help="print the project summary as JSON")
    p.set_defaults(handler=_init)

    p = weak_sub.add_parser(
        "train",
        help="train the next phase's model",
        description="Train phase k+1 on the seed data + accepted weak labels (weighted "
        "--weak-weight) + hand labels. A killed run resumes from its last checkpoint.",
    )
    p.add_argument("project", metavar="PROJ", help=_PROJECT_HELP)
    _train_flags(p)
    p.add_argument("--json", action="store_true", help="print the phase's training summary as JSON")
    p.set_defaults(handler=_train)

    p = weak_sub.add_parser(
        "predict",
        help="predict every frame not yet labelled with the current model",
        description="Run the current phase's model over every frame that is not accepted or "
        "hand-labelled; store the mask, the dominant line and a confidence score per frame. "
        "Frames already predicted in this phase are skipped, so a killed run carries on.",
    )
    p.add_argument("project", metavar="PROJ", help=_PROJECT_HELP)
    p.add_argument("--threads", type=positive_int, default=None, help="CPU threads for inference")
    add_runtime_arguments(p)
    p.add_argument("--json", action="store_true", help=_JSON_HELP)
    p.set_defaults(handler=_predict)

    p = weak_sub.add_parser(
        "sort",
        help="simulated expert: accept good predictions, reject bad ones",
        description="Judge every prediction awaiting a decision against ground truth the "
        "model never saw: accept if IoU >= --accept-iou. With --auto-accept/--auto-reject, "
        "confident predictions are decided by their score alone and only the middle band "
        "reaches the expert; the output says how many looks that saved and at what error.",
    )
    p.add_argument("project", metavar="PROJ", help=_PROJECT_HELP)
    p.add_argument("--oracle", required=True, metavar="GT_DIR", help=_ORACLE_HELP)
    _sort_flags(p)
    p.add_argument("--json", action="store_true", help=_JSON_HELP)
    p.set_defaults(handler=_sort)

    p = weak_sub.add_parser(
        "annotate",
        help="simulated expert: hand-label N rejected frames",
        description="Hand-label --budget rejected frames from ground truth, picking the "
        "challenging ones where the model failed (lowest IoU first).",
    )
    p.add_argument("project", metavar="PROJ", help=_PROJECT_HELP)
    p.add_argument("--oracle", required=True, metavar="GT_DIR", help=_ORACLE_HELP)
    p.add_argument(
        "--budget", type=int_at_least(0), required=True, metavar="N", help="number of frames to label by hand"
    )
    p.add_argument("--json", action="store_true", help=_JSON_HELP)
    p.set_defaults(handler=_annotate)

    p = weak_sub.add_parser(
        "run",
        help="the whole loop with the simulated expert",
        description="train -> predict -> sort -> annotate, --phases times; the last phase "
        "hand-labels every frame still rejected, so every frame ends labelled. Resumes "
        "where a killed run stopped.",
    )
    p.add_argument("project", metavar="PROJ", help=_PROJECT_HELP)
    p.add_argument("--oracle", required=True, metavar="GT_DIR", help=_ORACLE_HELP)
    p.add_argument("--phases", type=positive_int, default=3, help="training phases (default 3, as in the paper)")
    p.add_argument(
        "--budget-per-phase",
        type=int_at_least(0),
        default=None,
        metavar="N",
        help="hand labels per phase before the last (default: 8%% of the frames)",
    )
    _sort_flags(p)
    _train_flags(p)
    p.add_argument("--threads", type=positive_int, default=None, help="CPU threads for inference")
    p.add_argument("--json", action="store_true", help=_JSON_HELP)
    p.set_defaults(handler=_run)

    p = weak_sub.add_parser(
        "status",
        help="per phase: accepted, rejected, hand-labelled, remaining",
        description="What each phase did and where the project stands.",
    )
    p.add_argument("project", metavar="PROJ", help=_PROJECT_HELP)
    p.add_argument(
        "--json", action="store_true", help="machine-readable (fields: docs/weak-supervision.md, JSON fields)"
    )
    p.set_defaults(handler=_status)

    p = weak_sub.add_parser(
        "export",
        help="write the labelled frames as a dataset",
        description="Write OUT/<site>/images, OUT/<site>/masks and OUT/<site>/labels.jsonl "
        "(one line per frame with its label's origin: weak phase k, hand, or import).",
    )
    p.add_argument("project", metavar="PROJ", help=_PROJECT_HELP)
    p.add_argument("out", metavar="OUT", help="output dataset root")
    p.add_argument("--json", action="store_true", help=_JSON_HELP)
    p.set_defaults(handler=_export)

    p = weak_sub.add_parser(
        "import",
        help="import hand labels from CVAT XML, COCO JSON or LabelMe JSON",
        description="Read hand labels made in an annotation tool and store them as the hand labels of the "
        "project frames with the same file names. CVAT: 'CVAT for images 1.1' XML with polylines (drawn "
        "--width-px wide, or as wide as a numeric 'width_px' attribute says), polygons and masks. COCO: "
        "polygons and RLE. LabelMe: a .json file or a folder of them, linestrip/line and polygon/rectangle "
        "shapes. Nothing is written unless every image matches a frame of the project.",
    )
    p.add_argument("project", metavar="PROJ", help=_PROJECT_HELP)
    p.add_argument("file", metavar="FILE", help="annotation file (LabelMe: a file or a folder of .json files)")
    p.add_argument("--format", required=True, choices=("cvat", "coco", "labelme"), help="annotation format")
    p.add_argument(
        "--width-px",
        type=number_between(0),
        default=5.0,
        metavar="W",
        help="drawn width of polylines in pixels (default 5)",
    )
    p.add_argument(
        "--label",
        action="append",
        default=None,
        metavar="NAME",
        help="import only shapes with this label / category (repeatable; default: all)",
    )
    p.add_argument("--by", default=None, metavar="NAME", help="annotator name to record (default: your user name)")
    p.add_argument("--dry-run", action="store_true", help="check the file against the project, write nothing")
    p.add_argument(
        "--json",
        action="store_true",
        help="print {imported, frames, unmatched, labels, shapes, untouched_predictions, deleted_predictions} as JSON",
    )
    p.set_defaults(handler=_import)

    p = weak_sub.add_parser(
        "export-cvat",
        help="write the predictions as CVAT XML to correct them in CVAT",
        description="Write each frame's latest predicted mask as 'CVAT for images 1.1' XML (upload it to a CVAT "
        "task holding the frames with 'Upload annotations'); bring the corrections back with "
        "'clvit weak import PROJ FILE --format cvat'.",
    )
    p.add_argument("project", metavar="PROJ", help=_PROJECT_HELP)
    p.add_argument("out", metavar="OUT.xml", help="XML file to write")
    p.add_argument(
        "--status",
        type=comma_list("status", "predicted,rejected"),
        default=None,
        metavar="S,S",
        help="only frames with these statuses, e.g. predicted,rejected (default: every predicted frame)",
    )
    p.add_argument(
        "--shape",
        choices=("mask", "polygon"),
        default="mask",
        help="mask: CVAT brush masks, exact (CVAT >= 2.3); polygon: outlines, any CVAT (default mask)",
    )
    p.add_argument("--label", default="caveline", help="CVAT label name (default caveline)")
    p.add_argument("--json", action="store_true", help="print {images, shapes, path} as JSON")
    p.set_defaults(handler=_export_cvat)


# -------------------------------------------------------------------- shared flags
def _train_flags(p) -> None:
    add_config_arguments(p, TrainConfig, only=TRAIN_OPTIONS)
    p.add_argument(
        "--weak-weight", type=number_between(0), default=None, help="override the project's weak-label weight"
    )


def _sort_flags(p) -> None:
    p.add_argument(
        "--accept-iou", type=number_between(0, 1), default=0.5, help="IoU vs ground truth to accept (default 0.5)"
    )
    p.add_argument(
        "--accept-tolerance-f1",
        type=number_between(0, 1),
        default=None,
        metavar="F1",
        help="instead of --accept-iou: accept where the tolerance F1 (2 px) vs ground truth is >= F1, "
        "as a person judges a thin line: does the mask trace it",
    )
    p.add_argument(
        "--auto-accept",
        type=number_between(0, 1),
        default=None,
        metavar="SCORE",
        help="accept without asking when the confidence score is >= SCORE",
    )
    p.add_argument(
        "--auto-reject",
        type=number_between(0, 1),
        default=None,
        metavar="SCORE",
        help="reject without asking when the confidence score is < SCORE",
    )
    p.add_argument(
        "--auto-error",
        type=number_between(0, 1),
        default=None,
        metavar="SHARE",
        help="the expert spot-checks --check-share of the predictions; thresholds fitted to those "
        "verdicts (95%% bound on wrong automatic verdicts <= SHARE, e.g. 0.05) decide the clear cases",
    )
    p.add_argument(
        "--check-share",
        type=number_between(0, 1),
        default=0.25,
        metavar="SHARE",
        help="share of each phase's predictions the expert spot-checks with --auto-error (default 0.25)",
    )
    p.add_argument("--expert", default="oracle", help="name recorded for the simulated expert's decisions")


def _expert_policy(args):
    from ..weak.expert import ExpertPolicy

    return ExpertPolicy(
        accept_iou=args.accept_iou,
        accept_tolerance_f1=args.accept_tolerance_f1,
        auto_accept=args.auto_accept,
        auto_reject=args.auto_reject,
        auto_error=args.auto_error,
        check_share=args.check_share,
        budget_per_phase=getattr(args, "budget_per_phase", None),
        by=args.expert,
    )


def _train_overrides(args) -> dict:
    options = config_from_args(args, TrainConfig, only=TRAIN_OPTIONS)
    return {**options, "weak_weight": args.weak_weight} if args.weak_weight is not None else options


# -------------------------------------------------------------------- handlers
def _init(args) -> int:
    from ..shipped import SHIPPED_WEIGHTS
    from ..weak.project import Project

    start = args.start or ("none" if args.seed_data else "shipped")
    project = Project.create(
        args.project,
        args.pool,
        every=args.every,
        seed_data=args.seed_data,
        seed_sites=args.seed_sites,
        model=args.model,
        size=args.size,
        site=args.site,
        weak_weight=args.weak_weight,
        start_weights={"none": None, "shipped": SHIPPED_WEIGHTS}.get(start, start),
        progress=True,
    )
    counts = project.status_counts()
    summary = {"project": str(project.root), "frames": counts["total"], **project.config}
    report(
        args,
        summary,
        f"created {project.root}: {counts['total']} frames of site {summary['site']}; next: clvit weak "
        + (f"predict {args.project} (phase 1 is the start checkpoint)" if start != "none" else f"train {args.project}"),
    )
    return 0


def _train(args) -> int:
    from ..weak import phases
    from ..weak.project import Project

    with work_output(args):
        result = phases.train_phase(Project.open(args.project), **_train_overrides(args))
    report(
        args,
        result,
        f"phase {result['phase']}: trained on {result['samples']} samples "
        f"({result['seed_samples']} seed, {result['weak_samples']} weak, {result['hand_samples']} hand) "
        f"-> {result['checkpoint']}",
    )
    return 0


def _predict(args) -> int:
    from ..weak import phases
    from ..weak.project import Project

    with work_output(args):
        result = phases.predict_phase(
            Project.open(args.project), threads=args.threads, runtime=args.runtime, precision=args.precision
        )
    report(
        args,
        result,
        f"phase {result['phase']}: predicted {result['predicted']} frames "
        f"({result['skipped']} already done); mean score {result['mean_score']:.3f}",
    )
    return 0


def _sort(args) -> int:
    from ..weak import expert
    from ..weak.project import Project

    result = expert.sort_predictions(Project.open(args.project), args.oracle, _expert_policy(args))
    report(args, result, expert.format_sort(result))
    return 0


def _annotate(args) -> int:
    from ..weak import expert
    from ..weak.project import Project

    result = expert.annotate(Project.open(args.project), args.oracle, budget=args.budget)
    report(
        args, result, f"hand-labelled {result['hand_labelled']} frames ({result['rejected_left']} rejected frames left)"
    )
    return 0


def _run(args) -> int:
    from ..weak import phases
    from ..weak import report as weak_report
    from ..weak.project import Project

    policy = _expert_policy(args)
    with work_output(args):
        result = phases.run_loop(
            Project.open(args.project),
            args.oracle,
            phases=args.phases,
            policy=policy,
            threads=args.threads,
            **_train_overrides(args),
        )
    report(args, result, weak_report.format_status(result["status"]))
    return 0


def _status(args) -> int:
    from ..weak import report as weak_report
    from ..weak.project import Project

    status = weak_report.project_status(Project.open(args.project))
    report(args, status, weak_report.format_status(status))
    return 0


def _export(args) -> int:
    from ..weak.export import export_dataset
    from ..weak.project import Project

    result = export_dataset(Project.open(args.project), args.out)
    report(
        args,
        result,
        f"wrote {result['frames']} labelled frames ({result['weak']} weak, {result['hand']} hand) "
        f"to {result['site_dir']}",
    )
    return 0


def _import(args) -> int:
    from ..weak.formats import format_import, import_hand_labels
    from ..weak.project import Project

    with Project.open(args.project) as project:
        result = import_hand_labels(
            project,
            args.file,
            args.format,
            by=args.by or default_expert(),
            width_px=args.width_px,
            labels=args.label,
            dry_run=args.dry_run,
        )
    report(args, result, format_import(result, args.file, dry_run=args.dry_run))
    return 0


def _export_cvat(args) -> int:
    from ..weak.formats import export_cvat
    from ..weak.project import Project

    with Project.open(args.project) as project:
        result = export_cvat(project, args.out, statuses=args.status, shape=args.shape, label=args.label)
    report(args, result, f"wrote {result['shapes']} {args.shape}s for {result['images']} frames to {result['path']}")
    return 0
