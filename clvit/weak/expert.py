"""The simulated expert and its policy: judges predictions against ground truth the model never sees.

    policy = ExpertPolicy(accept_iou=0.5, auto_error=0.05)
    sort_predictions(project, "gt/", policy)    # accept / reject every prediction awaiting a decision
    annotate(project, "gt/", budget=50)         # hand-label the 50 worst rejected frames

A careful expert accepts a prediction when it is good enough to train on; we model that as
IoU >= `accept_iou` against the true mask (default 0.5), or, with `accept_tolerance_f1`, as a
tolerance F1 (2 px, clvit.metrics) at least that high: a person looking at a thin line asks
whether the mask traces it, and a mask one pixel off a 1 px line traces it at IoU 0. For the hand labels it draws "the
challenging samples where the model failed" (paper Sec. III-C.4): the rejected frames with
the lowest IoU first, their true mask standing in for the drawing.

Beyond the paper, `sort_predictions` can let the model's confidence decide the clear cases:
a prediction scoring >= `auto_accept` is accepted and one scoring < `auto_reject` rejected
without a look; only the band in between goes to the expert. With `auto_error` the thresholds
are fitted to a spot check of the phase's own predictions (clvit.weak.confidence). Since the
oracle knows the truth it also records how often those automatic verdicts disagree with what
the expert would have said: the price of every look spared (`confidence_tradeoff` measures it
for any finished project).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.synth.writer import read_rope
from ..errors import ClvitError
from ..io import read_mask
from ..metrics import SegmentationScores, mask_iou
from .confidence import auto_verdict, calibrate_thresholds
from .project import Frame, Project

AUTO_BY = "auto:confidence"
CHECK_SHARE = 0.25  # share of a phase's predictions the expert spot-checks to fit the thresholds
HAND_LABEL_SHARE = 0.08  # default hand labels per phase before the last, as a share of the frames


@dataclass(frozen=True)
class ExpertPolicy:
    """How the simulated expert decides; the flags of `clvit weak sort` and `clvit weak run`.

    accept_iou        accept a prediction whose IoU against the truth is at least this
    accept_tolerance_f1   instead, accept one whose tolerance F1 (2 px) is at least this
    auto_accept       accept without a look when the confidence score is >= this (None: never)
    auto_reject       reject without a look when the score is < this (None: never)
    auto_error        instead, fit both thresholds to a spot check of `check_share` of each
                      phase's predictions, aiming at this share of wrong automatic verdicts
    check_share       share of a phase's predictions the spot check looks at
    budget_per_phase  hand labels per phase before the last (None: 8 % of the frames)
    by                the name recorded with the expert's decisions

    Checked when made, so a bad value fails before any training:
    >>> ExpertPolicy(accept_iou=1.5)
    Traceback (most recent call last):
    clvit.errors.ClvitError: --accept-iou 1.5: expected a number in [0, 1]
    """

    accept_iou: float = 0.5
    accept_tolerance_f1: float | None = None
    auto_accept: float | None = None
    auto_reject: float | None = None
    auto_error: float | None = None
    check_share: float = CHECK_SHARE
    budget_per_phase: int | None = None
    by: str = "oracle"

    def __post_init__(self) -> None:
        if not 0.0 <= self.accept_iou <= 1.0:
            raise ClvitError(f"--accept-iou {self.accept_iou}: expected a number in [0, 1]")
        if self.accept_tolerance_f1 is not None and not 0.0 <= self.accept_tolerance_f1 <= 1.0:
            raise ClvitError(f"--accept-tolerance-f1 {self.accept_tolerance_f1}: expected a number in [0, 1]")
        if self.auto_accept is not None and self.auto_reject is not None and self.auto_reject > self.auto_accept:
            raise ClvitError(f"--auto-reject {self.auto_reject} is above --auto-accept {self.auto_accept}")
        if not 0.0 < self.check_share <= 1.0:
            raise ClvitError(f"--check-share {self.check_share}: expected a share in (0, 1]")
        if self.auto_error is not None and not 0.0 < self.auto_error < 0.5:
            raise ClvitError(f"--auto-error {self.auto_error}: expected a share in (0, 0.5)")
        if self.budget_per_phase is not None and self.budget_per_phase < 0:
            raise ClvitError(f"--budget-per-phase {self.budget_per_phase}: must be 0 or more")

    def budget(self, frames: int) -> int:
        """Hand labels per phase before the last, for a project of `frames` frames."""
        if self.budget_per_phase is not None:
            return self.budget_per_phase
        return max(1, round(HAND_LABEL_SHARE * frames))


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


def prediction_and_truth(
    project: Project, frame: Frame, gt_dir: Path, phase: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The frame's (latest) predicted mask and its true mask."""
    pred_path = project.prediction_mask_path(frame, phase)
    if pred_path is None:
        raise ClvitError(f"frame {frame.name}: has no prediction")
    pred = read_mask(pred_path)
    return pred, true_mask(gt_dir, frame, pred.shape)


def prediction_iou(project: Project, frame: Frame, gt_dir: Path, phase: int | None = None) -> float:
    """IoU of the frame's (latest) prediction against its true mask."""
    return mask_iou(*prediction_and_truth(project, frame, gt_dir, phase))


def prediction_agreement(project: Project, frame: Frame, gt_dir: Path, phase: int | None = None) -> tuple[float, float]:
    """(IoU, tolerance F1 at 2 px) of the frame's (latest) prediction against its true mask,
    judged as `judge` judges (against the whole rope too, where a ropes/ folder holds it)."""
    pred, true = prediction_and_truth(project, frame, gt_dir, phase)
    return judge(pred, true, rope_mask(gt_dir, frame, pred.shape))


def judge(pred: np.ndarray, true: np.ndarray, rope: np.ndarray | None = None) -> tuple[float, float]:
    """(IoU, tolerance F1 at 2 px) of a predicted mask, as the simulated expert weighs it.

    Where `true` marks only the rope a person can see and `rope` the whole of it (`clvit synth
    --truth seen`), the tolerance F1 is judged as a person would: recall against what can be
    seen, precision against the rope - a prediction that follows the rope on into the dark is
    not wrong, only unverifiable."""
    scores = SegmentationScores(tolerance_px=2.0)
    iou = scores.update(pred, true, rope)
    result = scores.result()
    if rope is not None and not true.any():
        # Nothing of the rope can be seen, so nothing had to be found (recall 1): what is
        # claimed is judged against the rope - a model may trace a line too faint for the rule.
        precision = result["tolerance_precision"]
        return iou, 2 * precision / (1 + precision)
    return iou, result["tolerance_f1"]


def rope_mask(gt_dir: Path, frame: Frame, shape: tuple[int, int]) -> np.ndarray | None:
    """The whole rope of a frame whose true mask marks only what can be seen: SITE/ropes/<name>.png
    beside SITE/masks (`clvit synth --truth seen`); None for an ordinary truth."""
    return read_rope(gt_dir / f"{frame.name}.png", shape)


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


def confidence_tradeoff(
    project: Project,
    max_errors: Iterable[float] = (0.05, 0.1, 0.2),
    check_share: float = CHECK_SHARE,
    repeats: int = 20,
) -> list[dict]:
    """How many looks the confidence score would have spared, and at what error, measured on the
    expert's own verdicts: per phase, a random `check_share` of its verdicts stands in for the
    spot check, thresholds fitted to it (`calibrate_thresholds`) decide the rest where they
    can; averaged over `repeats` random spot checks (seeded, so the numbers are reproducible).

    Per target error: judged (verdicts), spared (mean number the thresholds would have decided),
    wrong (mean number of those against the expert), spared_share, error (wrong / spared), and
    per phase. Later models would have trained on the automatic labels; that knock-on effect is
    not in these numbers (`weak run --auto-error` measures it).
    """
    phases = sorted(
        {
            d.phase
            for d in project.decisions(include_undone=False)
            if d.action in ("accept", "reject") and d.phase is not None
        }
    )
    verdicts = {k: expert_verdicts(project, [k]) for k in phases}
    out = []
    for target in max_errors:
        rows = []
        for k in phases:
            v = verdicts[k]
            rng = np.random.default_rng(k)
            spared = wrong = 0
            for _ in range(repeats):
                order = rng.permutation(len(v))
                n_check = math.ceil(check_share * len(v))
                accept_at, reject_below = calibrate_thresholds([v[i] for i in order[:n_check]], target)
                for i in order[n_check:]:
                    verdict = auto_verdict(v[i][0], accept_at, reject_below)
                    if verdict is not None:
                        spared, wrong = spared + 1, wrong + (verdict != v[i][1])
            rows.append({"phase": k, "judged": len(v), "spared": spared / repeats, "wrong": wrong / repeats})
        judged, spared, wrong = (sum(r[key] for r in rows) for key in ("judged", "spared", "wrong"))
        out.append(
            {
                "max_error": target,
                "check_share": check_share,
                "judged": judged,
                "spared": spared,
                "wrong": wrong,
                "spared_share": spared / judged if judged else 0.0,
                "error": wrong / spared if spared else 0.0,
                "phases": rows,
            }
        )
    return out


def sort_predictions(project: Project, gt: str | os.PathLike, policy: ExpertPolicy = ExpertPolicy()) -> dict:
    """Decide every frame whose prediction awaits a decision (status "predicted").

    With `policy.auto_error`, the expert first spot-checks a random `policy.check_share` of
    this phase's predictions; thresholds fitted to those verdicts (`calibrate_thresholds`,
    aiming at `auto_error` wrong automatic verdicts) decide the clear cases among the rest,
    and the expert judges the band in between. Fitted on this phase's model, not an earlier
    one: a better model shifts what a score means.

    Returns counts: judged, accepted, rejected, expert_decisions, auto_accepted, auto_rejected,
    auto_wrong (automatic verdicts the expert would have reversed), auto_error (auto_wrong /
    automatic verdicts), spared_share (automatic verdicts / judged), and the mean IoU of the
    accepted labels (label_iou_accepted) - how clean the weak labels are.
    """
    accept_iou, auto_accept, auto_reject = policy.accept_iou, policy.auto_accept, policy.auto_reject
    gt_dir = resolve_ground_truth(gt)
    frames = project.frames(status="predicted", order="score_desc")
    phase = max((f.phase or 0 for f in frames), default=project.current_phase)
    counts = dict(judged=0, accepted=0, rejected=0, expert_decisions=0, auto_accepted=0, auto_rejected=0, auto_wrong=0)
    accepted_ious = []

    def judge(frame: Frame, auto: bool | None) -> None:
        iou, tolerance_f1 = prediction_agreement(project, frame, gt_dir)
        if policy.accept_tolerance_f1 is None:
            expert_says = iou >= accept_iou
        else:
            expert_says = tolerance_f1 >= policy.accept_tolerance_f1
        verdict, who = (expert_says, policy.by) if auto is None else (auto, AUTO_BY)
        project.decide(
            frame.id,
            "accept" if verdict else "reject",
            by=who,
            detail={
                "iou": round(iou, 4),
                "tolerance_f1": round(tolerance_f1, 4),
                "expert_verdict": "accept" if expert_says else "reject",
                "score": frame.score,
            },
        )
        counts["judged"] += 1
        counts["accepted" if verdict else "rejected"] += 1
        if who == AUTO_BY:
            counts["auto_accepted" if verdict else "auto_rejected"] += 1
            counts["auto_wrong"] += verdict != expert_says
        else:
            counts["expert_decisions"] += 1
        if verdict:
            accepted_ious.append(iou)

    checked = 0
    if policy.auto_error is not None and auto_accept is None and auto_reject is None:
        # The spot check: a seeded random share, counting verdicts given before a resume.
        done = expert_verdicts(project, [phase])
        n_check = max(0, math.ceil(policy.check_share * (len(frames) + len(done))) - len(done))
        order = np.random.default_rng(phase).permutation(len(frames))
        spot = [frames[i] for i in sorted(order[:n_check])]
        for frame in spot:
            judge(frame, None)
        checked = len(done) + len(spot)
        auto_accept, auto_reject = calibrate_thresholds(expert_verdicts(project, [phase]), policy.auto_error)
        spot_ids = {f.id for f in spot}
        frames = [f for f in frames if f.id not in spot_ids]
    for frame in frames:
        judge(frame, auto_verdict(frame.score or 0.0, auto_accept, auto_reject))
    auto = counts["auto_accepted"] + counts["auto_rejected"]
    return {
        "phase": phase,
        **counts,
        "auto_error": counts["auto_wrong"] / auto if auto else 0.0,
        "spared_share": auto / counts["judged"] if counts["judged"] else 0.0,
        "label_iou_accepted": float(np.mean(accepted_ious)) if accepted_ious else None,
        "accept_iou": accept_iou if policy.accept_tolerance_f1 is None else None,  # the rule that was used
        "accept_tolerance_f1": policy.accept_tolerance_f1,
        "auto_accept": auto_accept,
        "auto_reject": auto_reject,
        "auto_error_target": policy.auto_error,
        "spot_checked": checked,
    }


def format_sort(result: dict) -> str:
    text = (
        f"phase {result['phase']}: judged {result['judged']} predictions: {result['accepted']} accepted, "
        f"{result['rejected']} rejected; {result['expert_decisions']} by the expert"
    )
    if result["auto_accepted"] or result["auto_rejected"]:
        text += (
            f", {result['auto_accepted'] + result['auto_rejected']} by confidence "
            f"({result['spared_share']:.0%} of looks spared, {result['auto_error']:.1%} of them wrong)"
        )
    return text


def annotate(project: Project, gt: str | os.PathLike, budget: int | None, by: str = "oracle") -> dict:
    """Hand-label up to `budget` rejected frames (None: all of them) from ground truth,
    the worst predictions (lowest IoU, then lowest score) first."""
    if budget is not None and budget < 0:
        raise ClvitError(f"--budget {budget}: must be 0 or more")
    gt_dir = resolve_ground_truth(gt)
    rejected = project.frames(status="rejected")
    ranked = sorted(
        rejected,
        key=lambda f: (
            prediction_iou(project, f, gt_dir) if project.prediction(f) else 0.0,
            f.score if f.score is not None else 0.0,
            f.name,
        ),
    )
    chosen = ranked if budget is None else ranked[:budget]
    for frame in chosen:
        shape = _image_shape(project, frame)
        project.save_hand_label(frame.id, true_mask(gt_dir, frame, shape), by=by, source="oracle")
    return {
        "hand_labelled": len(chosen),
        "rejected_left": len(rejected) - len(chosen),
        "frames": [f.name for f in chosen],
    }


def _image_shape(project: Project, frame: Frame) -> tuple[int, int]:
    pred = project.prediction_mask_path(frame)
    if pred is not None:
        return read_mask(pred).shape
    from ..io import read_image

    return read_image(project.image_path(frame)).shape[:2]
