"""`clvit demo`: the whole idea in a few minutes on a laptop CPU.

Render a three-cave synthetic dataset, train CL-ViT light on two caves, test on the third
(leave-one-out, as in the paper), and write a report with the metrics of the trained model next
to an untrained one and a classic image-processing threshold, plus overlay pictures.
All numbers come from synthetic data (the paper's real caves are not public).
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from ..errors import ClvitError
from ..io import read_image, read_mask, write_image, write_json, write_text
from ..metrics import SegmentationScores

SITES = ("florida", "mexico", "spain")


def classic_caveline_mask(image: np.ndarray) -> np.ndarray:
    """The non-learned baseline: a line is thin and brighter than the rock around it, so take the
    white top-hat of the brightest channel (kernel ~1/40 of the width) and Otsu-threshold it."""
    grey = image.max(axis=2)
    k = max(7, image.shape[1] // 40) | 1
    tophat = cv2.morphologyEx(grey, cv2.MORPH_TOPHAT, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    _, mask = cv2.threshold(tophat, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return mask.astype(np.uint8)


def overlay(image: np.ndarray, pred: np.ndarray, true: np.ndarray | None = None) -> np.ndarray:
    """Prediction in magenta, ground truth in green (both: white), over a dimmed frame."""
    out = (image.astype(np.float32) * 0.6).astype(np.uint8)
    p, t = pred.astype(bool), (true.astype(bool) if true is not None else np.zeros_like(pred, bool))
    out[t & ~p] = (40, 230, 40)
    out[p & ~t] = (255, 0, 200)
    out[p & t] = (255, 255, 255)
    return out


def contact_sheet(tiles: list[np.ndarray], columns: int, labels: list[str] | None = None) -> np.ndarray:
    """Tiles of equal size in a grid, each with an optional caption."""
    h, w = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * (h + 4), columns * (w + 4), 3), 20, np.uint8)
    for i, tile in enumerate(tiles):
        y, x = (i // columns) * (h + 4), (i % columns) * (w + 4)
        sheet[y : y + h, x : x + w] = tile
        if labels:
            cv2.putText(
                sheet, labels[i], (x + 4, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA
            )
    return sheet


def run_demo(
    out: str | Path = "demo-out",
    minutes: float = 8.0,
    per_site: int = 80,
    size=(320, 180),
    held_out: str = "mexico",
    model: str = "clvit-light",
    seed: int = 0,
    progress: bool = True,
) -> dict:
    from ..checkpoint import ModelMeta
    from ..data.dataset import find_samples
    from ..data.synth import write_dataset
    from ..inference import Predictor
    from ..models import create_model
    from ..train import TrainConfig, train

    if held_out not in SITES:
        raise ClvitError(f"held-out site {held_out!r}: choose one of {', '.join(SITES)}")
    out = Path(out)
    if (out / "run" / "state.safetensors").exists():
        raise ClvitError(f"{out}: holds an earlier demo; remove it or choose another --out")
    train_sites = [s for s in SITES if s != held_out]
    t0 = time.perf_counter()
    say = (lambda msg: print(msg, flush=True)) if progress else (lambda msg: None)

    say(f"[1/4] rendering {per_site} synthetic frames per site at {size[0]}x{size[1]} -> {out / 'data'}")
    write_dataset(out / "data", list(SITES), per_site=per_site, size=size, seed=seed, progress=progress)
    render_s = time.perf_counter() - t0

    say(f"[2/4] training {model} on {' + '.join(train_sites)} for up to {minutes:g} minutes")
    cfg = TrainConfig(
        model=model,
        data=str(out / "data"),
        train_sites=train_sites,
        val_site=held_out,
        out=str(out / "run"),
        size=tuple(size),
        epochs=1000,
        batch=8,
        seed=seed,
        max_minutes=minutes,
        progress=progress,
    )
    result = train(cfg)

    say(f"[3/4] evaluating on the held-out site {held_out}")
    samples = find_samples(out / "data", [held_out])
    trained = Predictor.from_weights(result.best)
    untrained = Predictor.from_model(create_model(model), ModelMeta(model=model, width=size[0], height=size[1]))
    scores = {name: SegmentationScores() for name in ("clvit", "untrained", "classic")}
    tiles, labels = [], []
    for i, s in enumerate(samples):
        image, true = read_image(s.image), read_mask(s.mask)
        pred = trained.mask(image)
        scores["clvit"].update(pred, true)
        scores["untrained"].update(untrained.mask(image), true)
        classic = classic_caveline_mask(image)
        scores["classic"].update(classic, true)
        if i < 8:
            tiles += [image, overlay(image, pred, true), overlay(image, classic, true)]
            labels += [s.name, f"{model}", "classic threshold"]
    metrics = {k: v.result() for k, v in scores.items()}

    say("[4/4] writing the report")
    write_image(out / "overlays.png", contact_sheet(tiles, 3, labels))
    summary = {
        "held_out": held_out,
        "train_sites": train_sites,
        "model": model,
        "size": list(size),
        "frames_per_site": per_site,
        "train_minutes": round(result.history[-1]["seconds"] / 60, 2),
        "epochs": result.history[-1]["epoch"],
        "render_seconds": round(render_s, 1),
        "total_seconds": round(time.perf_counter() - t0, 1),
        "best": str(result.best),
        "metrics": metrics,
    }
    write_json(out / "report.json", summary)
    write_text(out / "report.md", _report_markdown(summary, result.history))
    say(
        f"report: {out / 'report.md'}  (held-out IoU {metrics['clvit']['iou']:.3f}; "
        f"untrained {metrics['untrained']['iou']:.3f}; classic {metrics['classic']['iou']:.3f})"
    )
    return summary


def _report_markdown(summary: dict, history: list[dict]) -> str:
    m = summary["metrics"]
    rows = [
        ("CL-ViT light, trained", m["clvit"]),
        ("same model, untrained", m["untrained"]),
        ("classic top-hat + Otsu threshold", m["classic"]),
    ]
    lines = [
        "# clvit demo report",
        "",
        f"Synthetic data (rendered by `clvit synth`; not the paper's caves). Trained `{summary['model']}` "
        f"from scratch on **{' + '.join(summary['train_sites'])}** for {summary['train_minutes']} minutes "
        f"({summary['epochs']} epochs, {summary['size'][0]}x{summary['size'][1]}), tested on the held-out "
        f"site **{summary['held_out']}** ({m['clvit']['images']} frames).",
        "",
        "| detector | IoU | precision | recall | F1 | mean IoU per image | F1 within 2 px |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in rows:
        lines.append(
            f"| {name} | {r['iou']:.3f} | {r['precision']:.3f} | {r['recall']:.3f} | {r['f1']:.3f} "
            f"| {r['mean_iou']:.3f} | {r['tolerance_f1']:.3f} |"
        )
    lines += [
        "",
        "How the numbers are computed: see docs/cli.md, 'How the metrics are computed' (caveline-class "
        "pixels summed over the site; the "
        "2 px tolerance counts a predicted pixel as correct when a true pixel lies within 2 px).",
        "",
        "## Held-out frames",
        "",
        "Each row: the frame, CL-ViT's prediction, the classic threshold's. Magenta = predicted only, "
        "green = missed ground truth, white = both.",
        "",
        "![overlays](overlays.png)",
        "",
        "## Training",
        "",
        "| epoch | minutes | train loss | val loss | val IoU |",
        "|---|---|---|---|---|",
    ]
    for h in history:
        lines.append(
            f"| {h['epoch']} | {h['seconds'] / 60:.1f} | {h['train_loss']:.3f} | {h.get('val_loss', float('nan')):.3f} "
            f"| {h.get('val_iou', float('nan')):.3f} |"
        )
    return "\n".join(lines) + "\n"
