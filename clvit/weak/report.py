"""Where a labelling project stands: what `clvit weak status` prints.

    status = project_status(Project.open("proj"))    # a dict; field names: docs/weak-supervision.md, JSON fields
    print(format_status(status))                      # the table a person reads

Per phase: predicted, accepted, rejected, hand-labelled, remaining, the phase model's IoU
against ground truth (when the simulated expert evaluated it) and how well the confidence score
separated the expert's verdicts; for the project: the share of labels drawn by hand, how many
decisions the confidence score took and how often they went against the expert.
"""

from __future__ import annotations

from .confidence import verdict_auc
from .expert import confidence_tradeoff, expert_verdicts
from .project import Project


def project_status(project: Project) -> dict:
    """Everything `clvit weak status --json` prints (field names: docs/weak-supervision.md, JSON fields)."""
    config = project.config
    counts = project.status_counts()
    phases = project.phase_summary()
    for entry in phases:
        evaluation = config.get(f"evaluation_phase{entry['phase']}")
        for key in ("iou", "f1", "score_iou_spearman"):
            entry[key] = evaluation.get(key) if evaluation else None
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
    lines = [
        f"{status['project']}: site {status['site']}, {status['frames']} frames, "
        f"model {status['model']}, phase {status['current_phase']}"
    ]
    header = (
        f"{'phase':>5} {'predicted':>9} {'accepted':>8} {'rejected':>8} {'hand':>5} {'remaining':>9} "
        f"{'good %':>6} {'hand %':>6} {'IoU':>6}"
    )
    lines.append(header)
    for p in status["phases"]:
        iou = f"{p['iou']:.3f}" if p.get("iou") is not None else "-"
        lines.append(
            f"{p['phase']:>5} {p['predicted']:>9} {p['accepted']:>8} {p['rejected']:>8} "
            f"{p['hand_labelled']:>5} {p['remaining']:>9} {p['good_share']:>6.1%} {p['hand_share']:>6.1%} "
            f"{iou:>6}"
        )
    c = status["counts"]
    lines.append(
        f"now: {c['accepted']} weak labels, {c['hand_labelled']} hand labels, {c['predicted']} awaiting a "
        f"decision, {c['rejected']} rejected, {c['unlabelled']} not predicted; "
        f"{status['hand_share']:.1%} of labels drawn by hand"
    )
    tradeoff = [t for t in status.get("confidence_tradeoff", []) if t["judged"]]
    if tradeoff:
        lines.append(
            f"after a {tradeoff[0]['check_share']:.0%} spot check per phase, confidence could have decided: "
            + "; ".join(
                f"{t['spared']:.0f} of {t['judged']} verdicts at {t['error']:.1%} wrong (target {t['max_error']:.0%})"
                for t in tradeoff
            )
        )
    d = status["decisions"]
    if d["automatic"]:
        error = f", {d['automatic_error']:.1%} wrong" if d["automatic_error"] is not None else ""
        lines.append(
            f"decisions: {d['expert']} by the expert, {d['automatic']} by confidence "
            f"({d['spared_share']:.0%} spared{error})"
        )
    return "\n".join(lines)
