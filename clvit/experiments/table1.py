"""Table I of the paper: weak supervision over three leave-one-out cases, with the simulated expert.

For each leave-one-out case (two caves train, the third is new) and each model, a labelling
project over the new cave runs the loop of clvit.weak.phases for `phases` phases; after each
phase its model is scored on every frame of the new cave against ground truth (IoU, F1 as in
clvit.metrics). Alongside: the share of good (accepted) predictions per phase and the number of
hand labels, the paper's "15-20 % good after phase 1, another 34-47 % after phase 2, all 1050
frames within 3 phases with 200-250 hand labels".

    result = table1(data="data", models=["clvit-light"], phases=3, out="runs/table1", reduced=True)

Projects live in OUT/projects/<model>/<test site>; a killed run resumes where it stopped.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from ..errors import ClvitError
from ..io import list_images, write_json, write_text

# (training sites, test site), in the paper's order.
CASES = [(("florida", "spain"), "mexico"), (("florida", "mexico"), "spain"), (("spain", "mexico"), "florida")]

FULL = dict(size=(960, 540), epochs=20, frames_per_site=None, seed_frames_per_site=None)
# For a 2-core CPU (its timings: BENCHMARKS.md): 100 frames per site (so 200 seed frames and a
# pool of 100), 128x72, 8 epochs per phase.
REDUCED = dict(size=(128, 72), epochs=8, frames_per_site=100, seed_frames_per_site=100)


def table1(
    data: str | Path,
    models: list[str],
    phases: int = 3,
    out: str | Path = "runs/table1",
    size: tuple[int, int] | None = None,
    epochs: int | None = None,
    budget_per_phase: int | None = None,
    reduced: bool = False,
    cases: list[str] | None = None,
    accept_iou: float = 0.5,
    auto_error: float | None = None,
    batch: int = 8,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Run the Table I experiment; writes OUT/table1.json and OUT/table1.md and returns the JSON."""
    from .. import distributed
    from ..models import list_models
    from ..weak.expert import ExpertPolicy
    from ..weak.phases import run_loop
    from ..weak.project import Project

    distributed.setup()  # under torchrun: every process trains, rank 0 alone writes and decides

    data, out = Path(data), Path(out)
    setting = dict(REDUCED if reduced else FULL)
    if size is not None:
        setting["size"] = tuple(size)
    if epochs is not None:
        setting["epochs"] = epochs
    unknown = [m for m in models if m not in list_models()]
    if unknown or not models:
        raise ClvitError(f"models {', '.join(unknown) or '(none)'}: choose from {', '.join(list_models())}")
    chosen = [c for c in CASES if cases is None or c[1] in cases]
    if cases is not None and len(chosen) != len(set(cases)):
        raise ClvitError(f"--cases {','.join(cases)}: test sites are florida, mexico, spain")
    for site in {s for c in chosen for s in (*c[0], c[1])}:
        if not (data / site / "images").is_dir() or not (data / site / "masks").is_dir():
            raise ClvitError(f"{data / site}: needs images/ and masks/ (render data with 'clvit synth')")

    result = {
        "data": str(data),
        "phases": phases,
        "accept_iou": accept_iou,
        "auto_error": auto_error,
        "reduced": reduced,
        "size": list(setting["size"]),
        "epochs": setting["epochs"],
        "frames_per_site": setting["frames_per_site"],
        "budget_per_phase": budget_per_phase,
        "models": models,
        "cases": [],
    }
    for train_sites, test_site in chosen:
        case = {"train_sites": list(train_sites), "test_site": test_site, "models": {}}
        result["cases"].append(case)
        for model in models:
            start = time.perf_counter()
            project_dir = out / "projects" / model / test_site
            if not (project_dir / "project.db").is_file():
                distributed.on_rank0(_create_project, project_dir, data, train_sites, test_site, model, setting)
            project = Project.open(project_dir)
            policy = ExpertPolicy(accept_iou=accept_iou, auto_error=auto_error, budget_per_phase=budget_per_phase)
            run = run_loop(
                project,
                data / test_site,
                phases=phases,
                policy=policy,
                progress=progress,
                epochs=setting["epochs"],
                batch=batch,
                seed=seed,
            )
            status = run["status"]
            seconds = project.config.get("experiment_seconds", 0.0) + time.perf_counter() - start
            distributed.on_rank0(project.set_config, experiment_seconds=seconds)
            case["models"][model] = {
                "frames": status["frames"],
                "hand_labels": status["hand_labels"],
                "weak_labels": status["weak_labels"],
                "hand_share": status["hand_share"],
                "decisions": status["decisions"],
                "seconds": round(seconds, 1),
                "confidence_tradeoff": [
                    {k: v for k, v in t.items() if k != "phases"} for t in status["confidence_tradeoff"]
                ],
                "phases": [
                    {
                        k: p[k]
                        for k in (
                            "phase",
                            "iou",
                            "f1",
                            "good_share",
                            "accepted",
                            "rejected",
                            "hand_labelled",
                            "labelled",
                            "remaining",
                            "decided_automatically",
                            "score_iou_spearman",
                            "score_auc",
                        )
                    }
                    for p in status["phases"]
                ],
            }
            project.close()
            distributed.on_rank0(_write, out, result)  # after every model, so a long run shows its progress
    return result


def _create_project(project_dir: Path, data: Path, train_sites, test_site: str, model: str, setting: dict) -> None:
    from ..weak.project import Project

    pool = data / test_site / "images"
    project = Project.create(
        project_dir,
        pool,
        every=_every(pool, setting["frames_per_site"]),
        seed_data=data,
        seed_sites=list(train_sites),
        model=model,
        size=setting["size"],
        site=test_site,
    )
    seed_limit = setting["seed_frames_per_site"]
    if seed_limit:
        project.set_config(seed_every=max(_every(data / s / "images", seed_limit) for s in train_sites))
    project.close()


def _every(folder: Path, limit: int | None) -> int:
    """The --every that keeps at most `limit` of the folder's frames, spread over all of them."""
    if not limit:
        return 1
    return max(1, math.ceil(len(list_images(folder)) / limit))


def _write(out: Path, result: dict) -> None:
    write_json(out / "table1.json", result)
    write_text(out / "table1.md", table1_markdown(result))


def _pct(value) -> str:
    return "-" if value is None else f"{100 * value:.2f}"


def table1_markdown(result: dict) -> str:
    """Table I as Markdown (IoU / F1 in %, per model, test site and phase), then per case the
    share of good predictions per phase and the hand labels."""
    models = result["models"]
    lines = [
        "# Table I: weakly supervised multi-phase training",
        "",
        f"Data: `{result['data']}`; {result['phases']} phases; size {result['size'][0]}x{result['size'][1]}; "
        f"{result['epochs']} epochs per phase; accept IoU >= {result['accept_iou']}"
        + ("; reduced setting" if result["reduced"] else "")
        + ".",
        "",
        "| Training data | Test set | Phase | Metric | " + " | ".join(models) + " |",
        "|---|---|---|---|" + "---|" * len(models),
    ]
    for case in result["cases"]:
        train = " + ".join(s.capitalize() for s in case["train_sites"])
        for k in range(1, result["phases"] + 1):
            for metric in ("iou", "f1"):
                cells = []
                for m in models:
                    phases = case["models"].get(m, {}).get("phases", [])
                    entry = next((p for p in phases if p["phase"] == k), None)
                    cells.append(_pct(entry[metric]) if entry else "-")
                first = k == 1 and metric == "iou"
                lines.append(
                    f"| {train if first else ''} | {case['test_site'].capitalize() if first else ''} | "
                    f"{k if metric == 'iou' else ''} | {'IoU' if metric == 'iou' else 'F1'} | "
                    + " | ".join(cells)
                    + " |"
                )
    lines += [
        "",
        "## Labels per case",
        "",
        "Good predictions: accepted by the simulated expert in that phase, as a share of all frames; "
        "hand labels: drawn in that phase.",
        "",
        "| Test set | Model | Frames | Phase | Good predictions % | Hand labels | Remaining |",
        "|---|---|---|---|---|---|---|",
    ]
    for case in result["cases"]:
        for m, entry in case["models"].items():
            for p in entry["phases"]:
                lines.append(
                    f"| {case['test_site'].capitalize()} | {m} | {entry['frames']} | {p['phase']} | "
                    f"{100 * p['good_share']:.1f} | {p['hand_labelled']} | {p['remaining']} |"
                )
            lines.append(
                f"| {case['test_site'].capitalize()} | {m} | {entry['frames']} | all | "
                f"{100 * entry['weak_labels'] / max(entry['frames'], 1):.1f} | {entry['hand_labels']} | 0 |"
            )
    lines += [
        "",
        "## Confidence instead of a look (beyond the paper)",
        "",
        "The expert spot-checks a random quarter of each phase's predictions; thresholds fitted to those "
        "verdicts (95 % bound on the wrong share <= target) decide the clear cases among the rest. Measured "
        "on the expert's actual verdicts, mean of 20 random spot checks (per phase in table1.json: the "
        "score's Spearman correlation with IoU and its AUC for accepted vs rejected).",
        "",
        "| Test set | Model | Target error | Verdicts | Spared | Spared % | Wrong % |",
        "|---|---|---|---|---|---|---|",
    ]
    for case in result["cases"]:
        for m, entry in case["models"].items():
            for t in entry.get("confidence_tradeoff", []):
                lines.append(
                    f"| {case['test_site'].capitalize()} | {m} | {100 * t['max_error']:.0f} % | "
                    f"{t['judged']} | {t['spared']:.1f} | {100 * t['spared_share']:.1f} | "
                    f"{100 * t['error']:.1f} |"
                )
    return "\n".join(lines) + "\n"
