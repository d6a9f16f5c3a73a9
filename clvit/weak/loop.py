"""The weak-supervision loop, one step at a time (paper Sec. III-C.4, Fig. 6).

    project = Project.open("proj")
    train_phase(project)          # phase k+1: seed + accepted weak labels + hand labels
    predict_phase(project)        # phase k's model over every frame not yet labelled
    # ... an expert decides (clvit review), or the simulated one:
    oracle.sort_predictions(project, "gt/")
    oracle.annotate(project, "gt/", budget=50)
    run_loop(project, "gt/", phases=3)   # all of the above, phase after phase

Every step can be killed and re-run: `predict_phase` skips frames it already predicted in this
phase, `train_phase` resumes an unfinished run from its last saved state, the oracle only sees
frames still waiting, and `run_loop` starts again at the phase the project is in.

Confidence score (`prediction_score`), in [0, 1], for sorting the review grid and for deciding
the clear cases without a look; the geometric mean of three shares:
    stability = |p >= 0.75| / |p >= 0.25|   share of the loosely-caveline pixels the model is
                                            sure of (a crisp line: ~1; a smear: small)
    support   = votes of the dominant line / probability mass of the mask (clvit.lines):
                how much of the prediction one straight caveline explains (splotches and
                scattered false positives lower it)
    coverage  = length of the dominant line / length of its chord across the frame: how much
                of the line's way through the picture was found (a caveline rarely stops
                mid-frame; a short piece means missed parts)
An empty prediction, or one without a dominant line, scores 0.
The README (weak supervision, the confidence score) records how well it ranks predictions by
their true IoU on synthetic data.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np

from ..errors import ClvitError
from ..io import read_image, read_mask, write_image, write_text
from .project import Frame, Project

BATCH = 4  # frames per forward pass when predicting


def on_rank0(work, *args, **kwargs):
    """`work(*args, **kwargs)` in rank 0 alone, its result on every rank. Under torchrun only one
    process may predict, write the project or print; the others wait here, so every rank sees the
    same project state afterwards. A ClvitError there is raised on every rank. Without torchrun:
    just the call."""
    from .. import distributed  # imports torch: not at module level (clvit weak status stays quick)

    if not distributed.active():
        return work(*args, **kwargs)
    result, error = None, None
    if distributed.is_rank0():
        try:
            result = work(*args, **kwargs)
        except ClvitError as e:
            error = str(e)
    result, error = distributed.broadcast((result, error))
    distributed.barrier()
    if error:
        raise ClvitError(error)
    return result


# -------------------------------------------------------------------- confidence
def prediction_score(probability: np.ndarray, line: dict | None, threshold: float = 0.5) -> float:
    """Confidence in [0, 1] that a probability map is a correct caveline (see module docstring).
    `line` is the map's dominant line as `dominant_line` gives it (None: no line found)."""
    p = np.asarray(probability, dtype=np.float32)
    positive = p >= threshold
    if line is None or not positive.any():
        return 0.0
    stability = int((p >= 0.75).sum()) / int((p >= 0.25).sum())
    support = min(1.0, float(line["votes"]) / float(p[positive].sum()))
    coverage = line_coverage(line, p.shape[1], p.shape[0])
    return float((stability * support * coverage) ** (1 / 3))


def line_coverage(line: dict, width: int, height: int) -> float:
    """Length of the segment (x1, y1)-(x2, y2) / length of its line's chord across the
    width x height frame, in [0, 1]."""
    import cv2

    dx, dy = line["x2"] - line["x1"], line["y2"] - line["y1"]
    length = math.hypot(dx, dy)
    if length == 0:
        return 0.0
    reach = 2 * math.hypot(width, height) / length  # far beyond the frame on both sides
    inside, a, b = cv2.clipLine((0, 0, width, height),
                                (round(line["x1"] - reach * dx), round(line["y1"] - reach * dy)),
                                (round(line["x2"] + reach * dx), round(line["y2"] + reach * dy)))
    chord = math.hypot(b[0] - a[0], b[1] - a[1]) if inside else length
    return min(1.0, length / max(chord, 1.0))


def dominant_line(probability: np.ndarray) -> dict | None:
    """The dominant line of a probability map as clvit.lines gives it (dict), or None."""
    from ..lines import detect_lines

    result = detect_lines(probability)
    return result.dominant.to_dict() if result.dominant else None


# -------------------------------------------------------------------- predict
def predict_phase(project: Project, phase: int | None = None, threads: int | None = None,
                  progress: bool = True) -> dict:
    """Predict every frame that is not accepted or hand-labelled with phase `phase`'s model
    (default: the current one); frames already predicted in this phase are skipped."""
    from tqdm import tqdm

    from ..inference import Predictor

    phase = project.current_phase if phase is None else phase
    if phase < 1:
        raise ClvitError(f"{project.root}: no trained model yet; run 'clvit weak train {project.root}' first")
    checkpoint = project.checkpoint(phase)
    model_name = _relative(project, checkpoint)
    done = project.predicted_frame_ids(phase)
    waiting = project.frames(status=("unlabelled", "predicted", "rejected"))
    todo = [f for f in waiting if f.id not in done]
    start = time.perf_counter()
    scores = []
    if todo:
        predictor = Predictor.from_weights(checkpoint, threads=threads)
        threshold = predictor.meta.threshold
        for i in tqdm(range(0, len(todo), BATCH), desc=f"predict phase {phase}", unit="batch",
                      disable=not progress):
            chunk = todo[i:i + BATCH]
            images = [read_image(project.image_path(f)) for f in chunk]
            for frame, prob in zip(chunk, predictor.probabilities(images)):
                line = dominant_line(prob)
                score = prediction_score(prob, line, threshold)
                project.record_prediction(frame, phase, model_name, prob > threshold, score, line)
                scores.append(score)
    return {"phase": phase, "predicted": len(todo), "skipped": len(waiting) - len(todo),
            "mean_score": float(np.mean(scores)) if scores else 0.0,
            "seconds": round(time.perf_counter() - start, 2)}


# -------------------------------------------------------------------- train
def training_samples(project: Project, weak_weight: float | None = None) -> tuple[list, list, list]:
    """(seed, weak, hand) training samples: the seed sites' labelled frames, the accepted
    predictions (loss weight `weak_weight`, default the project's) and the hand labels (1.0)."""
    from ..data.dataset import Sample, find_samples

    config = project.config
    weak_weight = config["weak_weight"] if weak_weight is None else weak_weight
    seed = find_samples(config["seed_data"], config["seed_sites"]) if config["seed_sites"] else []
    seed = seed[::config.get("seed_every", 1)]  # a reduced experiment keeps every k-th seed frame
    weak, hand = [], []
    for frame, mask, _origin in project.labelled_frames():
        is_hand = frame.status == "hand_labelled"
        sample = Sample(image=project.image_path(frame), mask=mask, site=config["site"], name=frame.name,
                        weight=1.0 if is_hand else float(weak_weight))
        (hand if is_hand else weak).append(sample)
    return seed, weak, hand


def train_phase(project: Project, weak_weight: float | None = None, warm_start: bool = True,
                progress: bool = True, **options) -> dict:
    """Train the next phase (current + 1) on seed + weak + hand labels, or finish the run of a
    phase that was killed. With `warm_start`, phase k > 1 starts from phase k-1's weights
    (fine-tuning: cheaper than starting over, and it keeps what the seed sites taught).
    `options` are TrainConfig settings (epochs, batch, lr, recipe, seed, ...) other than those
    the project decides (model, size, out, initial weights)."""
    from ..train import train
    from ..train.config import config_with

    phase = project.current_phase + 1
    seed, weak, hand = training_samples(project, weak_weight)
    samples = seed + weak + hand
    if not samples:
        raise ClvitError(f"{project.root}: nothing to train on (give 'weak init' --seed-data/--seed-sites, "
                         "or label frames first)")
    out = project.model_dir(phase)
    config = project.config
    init = str(project.checkpoint(phase - 1)) if warm_start and phase > 1 else None
    cfg = config_with(dict(model=config["model"], model_kwargs=config.get("model_kwargs", {}), out=str(out),
                           size=project.size, init_weights=init, progress=progress), options)
    # A killed run left its state behind: carry on from it instead of starting over.
    # (Under torchrun every process trains; only rank 0 writes, in train() and below.)
    result = train(cfg, train_samples=samples, val_samples=[], resume=(out / "state.safetensors").is_file())
    info = {"phase": phase, "samples": len(samples), "seed_samples": len(seed), "weak_samples": len(weak),
            "hand_samples": len(hand), "weak_weight": config["weak_weight"] if weak_weight is None else weak_weight,
            "init_weights": _relative(project, Path(init)) if init else None, "history": result.history}
    # The last checkpoint, not "best": without a validation site, best would mean lowest
    # training loss of one batch, which says little.
    on_rank0(project.record_phase, phase, result.last, info)
    return {**{k: v for k, v in info.items() if k != "history"}, "checkpoint": str(result.last),
            "final": result.history[-1] if result.history else None}


# -------------------------------------------------------------------- evaluate
def evaluate_phase(project: Project, gt, phase: int | None = None, threads: int | None = None,
                   progress: bool = True) -> dict:
    """Phase `phase`'s model on every frame of the project against ground truth: the metrics of
    clvit.metrics plus how well the confidence score ranks predictions by their IoU."""
    from tqdm import tqdm

    from ..inference import Predictor
    from ..metrics import SegmentationScores
    from .oracle import resolve_ground_truth, true_mask

    phase = project.current_phase if phase is None else phase
    gt_dir = resolve_ground_truth(gt)
    predictor = Predictor.from_weights(project.checkpoint(phase), threads=threads)
    scores = SegmentationScores()
    confidence, ious = [], []
    frames = project.frames()
    for i in tqdm(range(0, len(frames), BATCH), desc=f"evaluate phase {phase}", unit="batch", disable=not progress):
        chunk = frames[i:i + BATCH]
        probs = predictor.probabilities([read_image(project.image_path(f)) for f in chunk])
        for frame, prob in zip(chunk, probs):
            pred = prob > predictor.meta.threshold
            ious.append(scores.update(pred, true_mask(gt_dir, frame, pred.shape)))
            line = dominant_line(prob)
            confidence.append(prediction_score(prob, line, predictor.meta.threshold))
    result = scores.result()
    result.update(phase=phase, score_iou_spearman=spearman(confidence, ious),
                  score_iou_pearson=_pearson(np.asarray(confidence), np.asarray(ious)))
    return result


def spearman(a, b) -> float | None:
    """Spearman rank correlation (average ranks for ties); None when either side is constant."""
    def ranks(x):
        x = np.asarray(x, dtype=np.float64)
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for value in np.unique(x):  # ties share their mean rank
            tie = x == value
            r[tie] = r[tie].mean()
        return r
    if len(a) < 2:
        return None
    return _pearson(ranks(a), ranks(b))


def _pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 2 or a.std() == 0 or b.std() == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


# -------------------------------------------------------------------- the whole loop
def run_loop(project: Project, gt, phases: int = 3, budget_per_phase: int | None = None, accept_iou: float = 0.5,
             auto_accept: float | None = None, auto_reject: float | None = None, by: str = "oracle",
             auto_error: float | None = None, check_share: float = 0.25, evaluate: bool = True, threads: int | None = None, progress: bool = True, **train_options) -> dict:
    """train -> predict -> sort -> annotate for phases 1..`phases` with the simulated expert.

    Before the last phase the expert hand-labels `budget_per_phase` rejected frames per phase
    (default 8 % of the frames); in the last phase every frame still rejected, so every frame
    ends labelled. With `evaluate`, each phase's model is also scored on all frames (ground
    truth) and the numbers kept in the project. With `auto_error`, the expert spot-checks
    `check_share` of each phase's predictions and the confidence score decides the clear cases
    among the rest (see oracle.sort_predictions). Re-running continues a killed run.
    """
    from .. import distributed
    from . import oracle

    distributed.setup()  # under torchrun: join the processes now, before any rank-0-only step
    if phases < 1:
        raise ClvitError(f"--phases {phases}: must be at least 1")
    total = project.status_counts()["total"]
    budget = budget_per_phase if budget_per_phase is not None else max(1, round(0.08 * total))
    if budget < 0:
        raise ClvitError(f"--budget-per-phase {budget}: must be 0 or more")
    oracle.resolve_ground_truth(gt)  # fail before hours of training, not after
    steps = []
    for k in range(max(1, project.current_phase), phases + 1):
        step: dict = {"phase": k}
        if project.current_phase < k:
            step["train"] = train_phase(project, progress=progress, **train_options)
        # Training needs every process; the rest is one process's work (it writes the project).
        step.update(on_rank0(_decide_phase, project, gt, k, k == phases, budget, accept_iou, auto_accept,
                             auto_reject, by, auto_error, check_share, evaluate, threads, progress))
        steps.append(step)
    return {"steps": steps, "status": on_rank0(project_status, project)}


def _decide_phase(project: Project, gt, k: int, last: bool, budget: int, accept_iou, auto_accept, auto_reject,
                  by, auto_error, check_share, evaluate, threads, progress) -> dict:
    """Phase k's predict -> sort -> annotate (-> evaluate) with the simulated expert."""
    from . import oracle

    step = {"predict": predict_phase(project, k, threads=threads, progress=progress)}
    step["sort"] = oracle.sort_predictions(project, gt, accept_iou, auto_accept, auto_reject, by=by,
                                           auto_error=auto_error, check_share=check_share)
    already = len(project.frames(status="hand_labelled", phase=k))
    step["annotate"] = oracle.annotate(project, gt, None if last else max(0, budget - already), by=by)
    if evaluate:
        key = f"evaluation_phase{k}"
        if key not in project.config:
            project.set_config(**{key: evaluate_phase(project, gt, k, threads=threads, progress=progress)})
        step["evaluation"] = project.config[key]
    return step


# -------------------------------------------------------------------- status
def project_status(project: Project) -> dict:
    """Everything `clvit weak status --json` prints (field names: README, weak supervision)."""
    config = project.config
    counts = project.status_counts()
    phases = project.phase_summary()
    for entry in phases:
        evaluation = config.get(f"evaluation_phase{entry['phase']}")
        for key in ("iou", "f1", "score_iou_spearman"):
            entry[key] = evaluation.get(key) if evaluation else None
    from .oracle import confidence_tradeoff, expert_verdicts, verdict_auc

    for entry in phases:
        entry["score_auc"] = verdict_auc(expert_verdicts(project, [entry["phase"]]))
    decisions = project.decisions(include_undone=False)
    verdicts = [d for d in decisions if d.action in ("accept", "reject")]
    automatic = [d for d in verdicts if d.by.startswith("auto")]
    judged_auto = [d for d in automatic if d.detail and "expert_verdict" in d.detail]
    auto_wrong = sum(d.detail["expert_verdict"] != d.action for d in judged_auto)
    labelled = counts["accepted"] + counts["hand_labelled"]
    return {
        "project": str(project.root),
        "site": config["site"],
        "model": config["model"],
        "frames": counts["total"],
        "current_phase": project.current_phase,
        "counts": counts,
        "phases": phases,
        "labelled": labelled,
        "remaining": counts["total"] - labelled,
        "weak_labels": counts["accepted"],
        "hand_labels": counts["hand_labelled"],
        "hand_share": counts["hand_labelled"] / labelled if labelled else 0.0,
        "hand_share_of_frames": counts["hand_labelled"] / counts["total"] if counts["total"] else 0.0,
        "decisions": {
            "expert": len(verdicts) - len(automatic),
            "automatic": len(automatic),
            "automatic_checked": len(judged_auto),
            "automatic_wrong": auto_wrong,
            "automatic_error": auto_wrong / len(judged_auto) if judged_auto else None,
            "spared_share": len(automatic) / len(verdicts) if verdicts else 0.0,
            "undone": sum(1 for d in project.decisions() if d.undone_at),
        },
        "confidence_tradeoff": confidence_tradeoff(project),
    }


def format_status(status: dict) -> str:
    lines = [f"{status['project']}: site {status['site']}, {status['frames']} frames, "
             f"model {status['model']}, phase {status['current_phase']}"]
    header = f"{'phase':>5} {'predicted':>9} {'accepted':>8} {'rejected':>8} {'hand':>5} {'remaining':>9} " \
             f"{'good %':>6} {'hand %':>6} {'IoU':>6}"
    lines.append(header)
    for p in status["phases"]:
        iou = f"{p['iou']:.3f}" if p.get("iou") is not None else "-"
        lines.append(f"{p['phase']:>5} {p['predicted']:>9} {p['accepted']:>8} {p['rejected']:>8} "
                     f"{p['hand_labelled']:>5} {p['remaining']:>9} {p['good_share']:>6.1%} {p['hand_share']:>6.1%} "
                     f"{iou:>6}")
    c = status["counts"]
    lines.append(f"now: {c['accepted']} weak labels, {c['hand_labelled']} hand labels, {c['predicted']} awaiting a "
                 f"decision, {c['rejected']} rejected, {c['unlabelled']} not predicted; "
                 f"{status['hand_share']:.1%} of labels drawn by hand")
    tradeoff = [t for t in status.get("confidence_tradeoff", []) if t["judged"]]
    if tradeoff:
        lines.append(f"after a {tradeoff[0]['check_share']:.0%} spot check per phase, confidence could have decided: "
                     + "; ".join(f"{t['spared']:.0f} of {t['judged']} verdicts at {t['error']:.1%} wrong "
                                 f"(target {t['max_error']:.0%})" for t in tradeoff))
    d = status["decisions"]
    if d["automatic"]:
        error = f", {d['automatic_error']:.1%} wrong" if d["automatic_error"] is not None else ""
        lines.append(f"decisions: {d['expert']} by the expert, {d['automatic']} by confidence "
                     f"({d['spared_share']:.0%} spared{error})")
    return "\n".join(lines)


# -------------------------------------------------------------------- export
def export_dataset(project: Project, out: str | os.PathLike) -> dict:
    """Write the labelled frames as OUT/<site>/images, masks and labels.jsonl.

    labels.jsonl has one JSON object per frame: name, image, mask (relative to OUT/<site>),
    origin ("weak" | "hand" | "import"), phase, source (the checkpoint that predicted a weak
    label, or the hand label's tool: polyline, brush, oracle, cvat, coco, labelme), decided_by,
    decided_at, score. Re-exporting to the same folder replaces the previous export.
    """
    site_dir = Path(out) / project.config["site"]
    index_path = site_dir / "labels.jsonl"
    if site_dir.exists() and any(site_dir.iterdir()) and not index_path.is_file():
        raise ClvitError(f"{site_dir}: exists and is not a previous 'weak export' (no labels.jsonl); choose another OUT")
    previous = set()
    if index_path.is_file():
        for line in index_path.read_text().splitlines():
            if line.strip():
                entry = json.loads(line)
                previous |= {entry["image"], entry["mask"]}
    records = []
    for frame, mask_path, _origin in project.labelled_frames():
        image_src = project.image_path(frame)
        image_rel = f"images/{image_src.name}"
        mask_rel = f"masks/{frame.name}.png"
        _copy_atomic(image_src, site_dir / image_rel)
        write_image(site_dir / mask_rel, read_mask(mask_path) * 255)
        records.append(_label_record(project, frame, image_rel, mask_rel))
    write_text(index_path, "".join(json.dumps(r) + "\n" for r in records))
    for stale in previous - {r["image"] for r in records} - {r["mask"] for r in records}:
        (site_dir / stale).unlink(missing_ok=True)  # a label undone since the last export
    weak = sum(r["origin"] == "weak" for r in records)
    return {"site_dir": str(site_dir), "frames": len(records), "weak": weak, "hand": len(records) - weak,
            "unlabelled": project.status_counts()["total"] - len(records)}


IMPORT_SOURCES = ("cvat", "coco", "labelme", "import")


def _label_record(project: Project, frame: Frame, image_rel: str, mask_rel: str) -> dict:
    if frame.status == "accepted":
        pred = project.prediction(frame, frame.phase)
        origin, source = "weak", pred.model
    else:
        origin = "import" if frame.label_source in IMPORT_SOURCES else "hand"
        source = frame.label_source
    return {"name": frame.name, "image": image_rel, "mask": mask_rel, "origin": origin, "phase": frame.phase,
            "source": source, "decided_by": frame.decided_by, "decided_at": frame.decided_at, "score": frame.score}


def _copy_atomic(src: Path, dst: Path) -> None:
    from ..io import write_bytes

    if dst.exists() and dst.stat().st_size == src.stat().st_size:
        return
    write_bytes(dst, src.read_bytes())


def _relative(project: Project, path: Path) -> str:
    path = Path(path).resolve()
    return path.relative_to(project.root).as_posix() if path.is_relative_to(project.root) else str(path)
