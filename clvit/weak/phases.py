"""The weak-supervision loop, one phase at a time (paper Sec. III-C.4, Fig. 6).

    project = Project.open("proj")
    train_phase(project)          # phase k+1: seed + accepted weak labels + hand labels
    predict_phase(project)        # phase k's model over every frame not yet labelled
    # ... an expert decides (clvit review), or the simulated one (clvit.weak.expert):
    expert.sort_predictions(project, "gt/", ExpertPolicy())
    expert.annotate(project, "gt/", budget=50)
    run_loop(project, "gt/", phases=3)   # all of the above, phase after phase
    evaluate_phase(project, "gt/")       # a phase's model against ground truth

Every step can be killed and re-run: `predict_phase` skips frames it already predicted in this
phase, `train_phase` resumes an unfinished run from its last saved state, the expert only sees
frames still waiting, and `run_loop` starts again at the phase the project is in.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..errors import ClvitError
from ..io import read_image
from .confidence import dominant_line, pearson, prediction_score, spearman
from .expert import ExpertPolicy, annotate, resolve_ground_truth, rope_mask, sort_predictions, true_mask
from .project import Project

BATCH = 4  # frames per forward pass when predicting


# -------------------------------------------------------------------- predict
def predict_phase(
    project: Project,
    phase: int | None = None,
    threads: int | None = None,
    progress: bool = True,
    runtime: str | None = None,
    precision: str = "auto",
) -> dict:
    """Predict every frame that is not accepted or hand-labelled with phase `phase`'s model
    (default: the current one); frames already predicted in this phase are skipped. `runtime`
    and `precision`: see Predictor.from_weights (the phase's checkpoint is exported in memory)."""
    from ..inference import Predictor
    from ..progress import progress_bar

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
        predictor = Predictor.from_weights(checkpoint, threads=threads, runtime=runtime, precision=precision)
        threshold = predictor.meta.threshold
        for i in progress_bar(
            range(0, len(todo), BATCH), desc=f"predict phase {phase}", unit="batch", enabled=progress
        ):
            chunk = todo[i : i + BATCH]
            images = [read_image(project.image_path(f)) for f in chunk]
            for frame, prob in zip(chunk, predictor.probabilities(images), strict=True):
                line = dominant_line(prob)
                score = prediction_score(prob, line, threshold)
                project.record_prediction(frame, phase, model_name, prob > threshold, score, line)
                scores.append(score)
    return {
        "phase": phase,
        "predicted": len(todo),
        "skipped": len(waiting) - len(todo),
        "mean_score": float(np.mean(scores)) if scores else 0.0,
        "seconds": round(time.perf_counter() - start, 2),
    }


# -------------------------------------------------------------------- train
def training_samples(project: Project, weak_weight: float | None = None) -> tuple[list, list, list]:
    """(seed, weak, hand) training samples: the seed sites' labelled frames, the accepted
    predictions (loss weight `weak_weight`, default the project's) and the hand labels (1.0)."""
    from ..data.dataset import Sample, find_samples

    config = project.config
    weak_weight = config["weak_weight"] if weak_weight is None else weak_weight
    seed = find_samples(config["seed_data"], config["seed_sites"]) if config["seed_sites"] else []
    seed = seed[:: config.get("seed_every", 1)]  # a reduced experiment keeps every k-th seed frame
    weak, hand = [], []
    for frame, mask, _origin in project.labelled_frames():
        is_hand = frame.status == "hand_labelled"
        sample = Sample(
            image=project.image_path(frame),
            mask=mask,
            site=config["site"],
            name=frame.name,
            weight=1.0 if is_hand else float(weak_weight),
        )
        (hand if is_hand else weak).append(sample)
    return seed, weak, hand


def train_phase(
    project: Project, weak_weight: float | None = None, warm_start: bool = True, progress: bool = True, **options
) -> dict:
    """Train the next phase (current + 1) on seed + weak + hand labels, or finish the run of a
    phase that was killed. With `warm_start`, phase k > 1 starts from phase k-1's weights
    (fine-tuning: cheaper than starting over, and it keeps what the seed sites taught).
    `options` are TrainConfig settings (epochs, batch, lr, recipe, seed, ...) other than those
    the project decides (model, size, out, initial weights)."""
    from ..distributed import on_rank0
    from ..train import train
    from ..train.config import config_with

    phase = project.current_phase + 1
    seed, weak, hand = training_samples(project, weak_weight)
    samples = seed + weak + hand
    if not samples:
        raise ClvitError(
            f"{project.root}: nothing to train on (give 'weak init' --seed-data/--seed-sites, or label frames first)"
        )
    out = project.model_dir(phase)
    config = project.config
    init = str(project.checkpoint(phase - 1)) if warm_start and phase > 1 else None
    cfg = config_with(
        dict(
            model=config["model"],
            model_kwargs=config.get("model_kwargs", {}),
            out=str(out),
            size=project.size,
            init_weights=init,
            progress=progress,
        ),
        options,
    )
    # A killed run left its state behind: carry on from it instead of starting over.
    # (Under torchrun every process trains; only rank 0 writes, in train() and below.)
    result = train(cfg, train_samples=samples, val_samples=[], resume=(out / "state.safetensors").is_file())
    info = {
        "phase": phase,
        "samples": len(samples),
        "seed_samples": len(seed),
        "weak_samples": len(weak),
        "hand_samples": len(hand),
        "weak_weight": config["weak_weight"] if weak_weight is None else weak_weight,
        "init_weights": _relative(project, Path(init)) if init else None,
        "history": result.history,
    }
    # The last checkpoint, not "best": without a validation site, best would mean lowest
    # training loss of one batch, which says little.
    on_rank0(project.record_phase, phase, result.last, info)
    return {
        **{k: v for k, v in info.items() if k != "history"},
        "checkpoint": str(result.last),
        "final": result.history[-1] if result.history else None,
    }


# -------------------------------------------------------------------- evaluate
def evaluate_phase(
    project: Project, gt, phase: int | None = None, threads: int | None = None, progress: bool = True
) -> dict:
    """Phase `phase`'s model on every frame of the project against ground truth: the metrics of
    clvit.metrics (judged as the expert judges: against ropes/ too where the truth is what can be
    seen) plus how well the confidence score ranks predictions by their IoU."""
    from ..inference import Predictor
    from ..metrics import SegmentationScores
    from ..progress import progress_bar

    phase = project.current_phase if phase is None else phase
    gt_dir = resolve_ground_truth(gt)
    predictor = Predictor.from_weights(project.checkpoint(phase), threads=threads)
    scores = SegmentationScores()
    confidence, ious = [], []
    frames = project.frames()
    for i in progress_bar(range(0, len(frames), BATCH), desc=f"evaluate phase {phase}", unit="batch", enabled=progress):
        chunk = frames[i : i + BATCH]
        probs = predictor.probabilities([read_image(project.image_path(f)) for f in chunk])
        for frame, prob in zip(chunk, probs, strict=True):
            pred = prob > predictor.meta.threshold
            ious.append(scores.update(pred, true_mask(gt_dir, frame, pred.shape), rope_mask(gt_dir, frame, pred.shape)))
            line = dominant_line(prob)
            confidence.append(prediction_score(prob, line, predictor.meta.threshold))
    result = scores.result()
    result.update(
        phase=phase, score_iou_spearman=spearman(confidence, ious), score_iou_pearson=pearson(confidence, ious)
    )
    return result


# -------------------------------------------------------------------- the whole loop
def run_loop(
    project: Project,
    gt,
    phases: int = 3,
    policy: ExpertPolicy | None = None,
    evaluate: bool = True,
    threads: int | None = None,
    progress: bool = True,
    **train_options,
) -> dict:
    """train -> predict -> sort -> annotate for phases 1..`phases` with the simulated expert.

    Before the last phase the expert hand-labels `policy.budget(frames)` rejected frames per
    phase (default 8 % of the frames); in the last phase every frame still rejected, so every
    frame ends labelled. With `evaluate`, each phase's model is also scored on all frames
    (ground truth) and the numbers kept in the project. With `policy.auto_error`, the expert
    spot-checks `policy.check_share` of each phase's predictions and the confidence score
    decides the clear cases among the rest (see expert.sort_predictions). Re-running continues
    a killed run.
    """
    from .. import distributed
    from .report import project_status

    policy = policy or ExpertPolicy()  # the defaults: accept at IoU 0.5, 8 % hand labels per phase

    distributed.setup()  # under torchrun: join the processes now, before any rank-0-only step
    if phases < 1:
        raise ClvitError(f"--phases {phases}: must be at least 1")
    budget = policy.budget(project.status_counts()["total"])
    resolve_ground_truth(gt)  # fail before hours of training, not after
    steps = []
    for k in range(max(1, project.current_phase), phases + 1):
        step: dict = {"phase": k}
        if project.current_phase < k:
            step["train"] = train_phase(project, progress=progress, **train_options)
        # Training needs every process; the rest is one process's work (it writes the project).
        step.update(
            distributed.on_rank0(
                _decide_phase, project, gt, k, k == phases, budget, policy, evaluate, threads, progress
            )
        )
        steps.append(step)
    return {"steps": steps, "status": distributed.on_rank0(project_status, project)}


def _decide_phase(
    project: Project,
    gt,
    k: int,
    last: bool,
    budget: int,
    policy: ExpertPolicy,
    evaluate: bool,
    threads: int | None,
    progress: bool,
) -> dict:
    """Phase k's predict -> sort -> annotate (-> evaluate) with the simulated expert."""
    step = {"predict": predict_phase(project, k, threads=threads, progress=progress)}
    step["sort"] = sort_predictions(project, gt, policy)
    already = len(project.frames(status="hand_labelled", phase=k))
    step["annotate"] = annotate(project, gt, None if last else max(0, budget - already), by=policy.by)
    if evaluate:
        key = f"evaluation_phase{k}"
        if key not in project.config:
            project.set_config(**{key: evaluate_phase(project, gt, k, threads=threads, progress=progress)})
        step["evaluation"] = project.config[key]
    return step


def _relative(project: Project, path: Path) -> str:
    path = Path(path).resolve()
    return path.relative_to(project.root).as_posix() if path.is_relative_to(project.root) else str(path)
