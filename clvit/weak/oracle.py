"""The simulated expert: judges predictions against ground truth the model never sees.

A careful expert accepts a prediction when it is good enough to train on; we model that as
IoU >= `accept_iou` against the true mask (default 0.5). For the hand labels it draws "the
challenging samples where the model failed" (paper Sec. III-C.4): the rejected frames with
the lowest IoU first, their true mask standing in for the drawing.

Beyond the paper, `sort_predictions` can let the model's confidence decide the clear cases:
a prediction scoring >= `auto_accept` is accepted and one scoring < `auto_reject` rejected
without a look; only the band in between goes to the expert. Since the oracle knows the truth
it also records how often those automatic verdicts disagree with what the expert would have
said: the price of every look spared.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import ClvitError
from ..io import read_mask
from ..metrics import mask_iou
from .project import Frame, Project

AUTO_BY = "auto:confidence"


def resolve_ground_truth(gt: str | os.PathLike) -> Path:
    """The folder of true masks <frame name>.png: GT_DIR itself, or GT_DIR/masks for a dataset site."""
    gt = Path(gt)
    if (gt / "masks").is_dir():
        gt = gt / "masks"
    if not gt.is_dir():
        raise ClvitError(f"{gt}: no such ground-truth folder (expected <name>.png masks or a site folder with masks/)")
    return gt


def true_mask(gt_dir: Path, frame: Frame, shape: tuple[int, int] | None = None) -> np.ndarray:
    path = gt_dir / f"{frame.name}.png"
    if not path.is_file():
        raise ClvitError(f"{path}: no ground-truth mask for frame {frame.name}")
    mask = read_mask(path)
    if shape is not None and mask.shape != tuple(shape):
        raise ClvitError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, frame is {shape[1]}x{shape[0]}")
    return mask


def prediction_iou(project: Project, frame: Frame, gt_dir: Path, phase: int | None = None) -> float:
    """IoU of the frame's (latest) prediction against its true mask."""
    pred_path = project.prediction_mask_path(frame, phase)
    if pred_path is None:
        raise ClvitError(f"frame {frame.name}: has no prediction")
    pred = read_mask(pred_path)
    return mask_iou(pred, true_mask(gt_dir, frame, pred.shape))


def calibrate_thresholds(verdicts: list[tuple[float, bool]], max_error: float,
                         min_support: int = 5) -> tuple[float | None, float | None]:
    """Confidence thresholds fitted to earlier verdicts [(score, accepted), ...].

    auto_accept: the lowest score such that of the predictions scoring >= it at most
    `max_error` were rejected; auto_reject: the highest threshold such that of those scoring
    below it at most `max_error` were accepted. Each must cover `min_support` verdicts, else
    None (no automatic verdicts on that side).
    """
    if not 0.0 <= max_error < 0.5:
        raise ClvitError(f"--auto-error {max_error}: expected a share in [0, 0.5)")
    ranked = sorted(verdicts, key=lambda v: -v[0])
    auto_accept, wrong = None, 0
    for n, (score, good) in enumerate(ranked, 1):
        wrong += not good
        tie_follows = n < len(ranked) and ranked[n][0] == score  # cut only between distinct scores
        if not tie_follows and n >= min_support and wrong / n <= max_error:
            auto_accept = score
    rising = ranked[::-1]
    auto_reject, wrong = None, 0
    for n, (score, good) in enumerate(rising, 1):
        wrong += good
        if n == len(rising) or rising[n][0] == score:
            continue
        if n >= min_support and wrong / n <= max_error:
            auto_reject = (score + rising[n][0]) / 2  # "score < auto_reject" covers exactly these n
    if auto_accept is not None and auto_reject is not None and auto_reject > auto_accept:
        auto_reject = auto_accept
    return auto_accept, auto_reject


def expert_verdicts(project: Project, phases: Iterable[int]) -> list[tuple[float, bool]]:
    """(prediction score, accepted) of every verdict a person (or the simulated expert) gave on
    the predictions of `phases` - the last one per frame and phase, undone ones left out."""
    phases = set(phases)
    last = {}
    for d in project.decisions(include_undone=False):
        if d.action in ("accept", "reject") and d.phase in phases and not d.by.startswith("auto"):
            last[(d.frame_id, d.phase)] = d.action == "accept"
    out = []
    for (frame_id, phase), accepted in last.items():
        pred = project.prediction(frame_id, phase)
        if pred is not None:
            out.append((pred.score, accepted))
    return out


def confidence_tradeoff(project: Project, max_errors: Iterable[float] = (0.02, 0.05, 0.1)) -> list[dict]:
    """How many looks the confidence score would have spared, and at what error, measured on the
    expert's own verdicts: for each phase k >= 2, thresholds fitted to the verdicts of phases
    < k (as `sort_predictions(auto_error=...)` would) are applied to phase k's verdicts.

    Per target error: judged (phase >= 2 verdicts), spared (those the thresholds would have
    decided), wrong (of the spared, decided against the expert), spared_share, error, and the
    same per phase with its thresholds. Later phases' models would have trained on the
    automatic labels; that knock-on effect is not in these numbers.
    """
    phases = sorted({d.phase for d in project.decisions(include_undone=False)
                     if d.action in ("accept", "reject") and d.phase is not None})
    verdicts = {k: expert_verdicts(project, [k]) for k in phases}
    out = []
    for target in max_errors:
        rows = []
        for k in phases[1:]:
            earlier = [v for j in phases if j < k for v in verdicts[j]]
            accept_at, reject_below = calibrate_thresholds(earlier, target)
            spared = wrong = 0
            for score, good in verdicts[k]:
                if accept_at is not None and score >= accept_at:
                    spared, wrong = spared + 1, wrong + (not good)
                elif reject_below is not None and score < reject_below:
                    spared, wrong = spared + 1, wrong + good
            rows.append({"phase": k, "judged": len(verdicts[k]), "spared": spared, "wrong": wrong,
                         "auto_accept": accept_at, "auto_reject": reject_below})
        judged, spared, wrong = (sum(r[key] for r in rows) for key in ("judged", "spared", "wrong"))
        out.append({"max_error": target, "judged": judged, "spared": spared, "wrong": wrong,
                    "spared_share": spared / judged if judged else 0.0,
                    "error": wrong / spared if spared else 0.0, "phases": rows})
    return out


def sort_predictions(project: Project, gt: str | os.PathLike, accept_iou: float = 0.5,
                     auto_accept: float | None = None, auto_reject: float | None = None,
                     by: str = "oracle", auto_error: float | None = None) -> dict:
    """Decide every frame whose prediction awaits a decision (status "predicted").

    With `auto_error`, thresholds not given are fitted (`calibrate_thresholds`) to the
    expert's verdicts of the earlier phases, aiming at that share of wrong automatic verdicts.

    Returns counts: judged, accepted, rejected, expert_decisions, auto_accepted, auto_rejected,
    auto_wrong (automatic verdicts the expert would have reversed), auto_error (auto_wrong /
    automatic verdicts), spared_share (automatic verdicts / judged), and the mean IoU of the
    accepted labels (label_iou_accepted) - how clean the weak labels are.
    """
    if not 0.0 <= accept_iou <= 1.0:
        raise ClvitError(f"--accept-iou {accept_iou}: expected a number in [0, 1]")
    if auto_accept is not None and auto_reject is not None and auto_reject > auto_accept:
        raise ClvitError(f"--auto-reject {auto_reject} is above --auto-accept {auto_accept}")
    gt_dir = resolve_ground_truth(gt)
    frames = project.frames(status="predicted", order="score_desc")
    phase = max((f.phase or 0 for f in frames), default=project.current_phase)
    calibrated_on = 0
    if auto_error is not None:
        verdicts = expert_verdicts(project, range(1, phase))
        calibrated_on = len(verdicts)
        fitted_accept, fitted_reject = calibrate_thresholds(verdicts, auto_error)
        auto_accept = fitted_accept if auto_accept is None else auto_accept
        auto_reject = fitted_reject if auto_reject is None else auto_reject
    counts = dict(judged=0, accepted=0, rejected=0, expert_decisions=0, auto_accepted=0, auto_rejected=0,
                  auto_wrong=0)
    accepted_ious = []
    for frame in frames:
        iou = prediction_iou(project, frame, gt_dir)
        expert_says = "accept" if iou >= accept_iou else "reject"
        score = frame.score if frame.score is not None else 0.0
        if auto_accept is not None and score >= auto_accept:
            verdict, who = "accept", AUTO_BY
        elif auto_reject is not None and score < auto_reject:
            verdict, who = "reject", AUTO_BY
        else:
            verdict, who = expert_says, by
        project.decide(frame.id, verdict, by=who,
                       detail={"iou": round(iou, 4), "expert_verdict": expert_says, "score": score})
        counts["judged"] += 1
        counts["accepted" if verdict == "accept" else "rejected"] += 1
        if who == AUTO_BY:
            counts["auto_accepted" if verdict == "accept" else "auto_rejected"] += 1
            counts["auto_wrong"] += verdict != expert_says
        else:
            counts["expert_decisions"] += 1
        if verdict == "accept":
            accepted_ious.append(iou)
    auto = counts["auto_accepted"] + counts["auto_rejected"]
    return {
        "phase": phase,
        **counts,
        "auto_error": counts["auto_wrong"] / auto if auto else 0.0,
        "spared_share": auto / counts["judged"] if counts["judged"] else 0.0,
        "label_iou_accepted": float(np.mean(accepted_ious)) if accepted_ious else None,
        "accept_iou": accept_iou, "auto_accept": auto_accept, "auto_reject": auto_reject,
        "auto_error_target": auto_error, "calibrated_on": calibrated_on,
    }


def format_sort(result: dict) -> str:
    text = (f"phase {result['phase']}: judged {result['judged']} predictions: {result['accepted']} accepted, "
            f"{result['rejected']} rejected; {result['expert_decisions']} by the expert")
    if result["auto_accepted"] or result["auto_rejected"]:
        text += (f", {result['auto_accepted'] + result['auto_rejected']} by confidence "
                 f"({result['spared_share']:.0%} of looks spared, {result['auto_error']:.1%} of them wrong)")
    return text


def annotate(project: Project, gt: str | os.PathLike, budget: int | None, by: str = "oracle") -> dict:
    """Hand-label up to `budget` rejected frames (None: all of them) from ground truth,
    the worst predictions (lowest IoU, then lowest score) first."""
    if budget is not None and budget < 0:
        raise ClvitError(f"--budget {budget}: must be 0 or more")
    gt_dir = resolve_ground_truth(gt)
    rejected = project.frames(status="rejected")
    ranked = sorted(rejected, key=lambda f: (prediction_iou(project, f, gt_dir) if project.prediction(f) else 0.0,
                                             f.score if f.score is not None else 0.0, f.name))
    chosen = ranked if budget is None else ranked[:budget]
    for frame in chosen:
        shape = _image_shape(project, frame)
        project.save_hand_label(frame.id, true_mask(gt_dir, frame, shape), by=by, source="oracle")
    return {"hand_labelled": len(chosen), "rejected_left": len(rejected) - len(chosen),
            "frames": [f.name for f in chosen]}


def _image_shape(project: Project, frame: Frame) -> tuple[int, int]:
    pred = project.prediction_mask_path(frame)
    if pred is not None:
        return read_mask(pred).shape
    from ..io import read_image
    return read_image(project.image_path(frame)).shape[:2]
