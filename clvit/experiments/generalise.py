"""`clvit experiment generalise`: does a detector work on looks it has never seen?

The protocol, on the broad renderer (clvit.data.synth):

1. Choose held-out families (`presets.FAMILIES`: a water colour cast, a line colour and width
   range, a scene type, ...). The training and validation frames are drawn from the broad space
   with every chosen family left out; each family's test frames are drawn from that family alone
   (and none of the other chosen ones), so a test frame shows exactly one unseen thing.
2. Train the model on the training frames (model selection on the in-distribution validation
   frames only: the held-out families are never looked at before testing).
3. On each family's frames, and on the validation frames for reference, score the model and the
   classic detector (top-hat + Otsu, clvit.demo) on the same frames: pixel IoU and tolerance F1
   (clvit.metrics), and the dominant line's angle and offset error (clvit.lines on the true mask
   against clvit.lines on the predicted mask), with the share of frames where a line was found.

    result = generalise("runs/gen", families=["tannic", "thin_white", "open_water"], size=(320, 180))

Writes OUT/generalise.json and OUT/generalise.md. Every figure comes from rendered frames: the
report says which families trained and which tested the model.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from ..errors import ClvitError
from ..io import read_image, read_mask, write_json, write_text
from ..metrics import SegmentationScores

DEFAULT_FAMILIES = ("tannic", "thin_white", "open_water")  # a colour cast, a line look, a scene type
TRAIN_SITE, VAL_SITE = "train", "val"


def dominant_line_error(predicted, true) -> tuple[float, float]:
    """(angle error deg in [0, 90], offset error px) between two `lines.Line`s.

    Angles live in [0, 180), so lines at 1 and 179 deg are 2 deg apart; their directions then point
    opposite ways, which flips the sign of the offset, so the offsets are compared with one negated.
    E.g. angle 1, offset +10 against angle 179, offset -12: 2 deg and |10 - 12| = 2 px.
    """
    from ..lines import acute_angle_deg

    angle = float(acute_angle_deg(predicted.angle_deg, true.angle_deg))
    flipped = abs(predicted.angle_deg - true.angle_deg) > 90.0
    offset = abs(predicted.offset_px + true.offset_px) if flipped else abs(predicted.offset_px - true.offset_px)
    return angle, float(offset)


class LineErrors:
    """Dominant-line errors over a set of frames (frames whose truth has no dominant line are skipped)."""

    def __init__(self):
        self.angles_deg, self.offsets_px, self.frames, self.missed = [], [], 0, 0

    def update(self, predicted_mask: np.ndarray, true_line) -> None:
        from ..lines import detect_lines

        if true_line is None:
            return
        self.frames += 1
        found = detect_lines(predicted_mask).dominant
        if found is None:
            self.missed += 1
            return
        angle, offset = dominant_line_error(found, true_line)
        self.angles_deg.append(angle)
        self.offsets_px.append(offset)

    def result(self) -> dict:
        def median(values):
            return round(float(np.median(values)), 2) if values else None

        return {
            "angle_error_deg_median": median(self.angles_deg),
            "offset_error_px_median": median(self.offsets_px),
            "line_found": round(1 - self.missed / self.frames, 4) if self.frames else None,
            "frames_with_line": self.frames,
        }


def generalise(
    out: str | Path,
    families=DEFAULT_FAMILIES,
    model: str = "clvit-light",
    size=(320, 180),
    train_frames: int = 300,
    val_frames: int = 30,
    test_frames: int = 30,
    epochs: int = 8,
    minutes: float | None = None,
    batch: int = 8,
    seed: int = 0,
    weights: str | Path | None = None,
    presets: int = 0,
    model_kwargs: dict | None = None,
    train_options: dict | None = None,
    truth: str = "rope",
    progress: bool = True,
) -> dict:
    """Run the protocol; returns (and writes to OUT/generalise.json) the scores per family.

    With `weights` an existing checkpoint is scored instead of training one (the report then
    cannot say which families trained it, unless it was trained by this protocol). `train_options`
    are more TrainConfig fields (e.g. max_steps, augment, lambda_thin). With `presets` N the three
    site styles (florida, mexico, spain) are trained on too, N frames each, and scored on N fresh
    frames each (another seed), so a broad model can be held against models of those styles.
    `truth` is write_dataset's (checked there, before anything is written): with "seen" every
    frame's mask marks only the rope a person can see (`clvit synth --truth seen`), the model
    trains on that, and is scored as the labelling loop's expert scores (recall against what
    can be seen, precision against the whole rope)."""
    from ..data.synth import FAMILIES, SITES, BroadSpace, write_dataset

    out = Path(out)
    families = list(families)
    unknown = [f for f in families if f not in FAMILIES]
    if unknown or not families:
        raise ClvitError(f"families {', '.join(unknown) or '(none)'}: choose from {', '.join(FAMILIES)}")
    for value, what in (
        (train_frames, "train frames"),
        (val_frames, "validation frames"),
        (test_frames, "test frames"),
        (epochs, "epochs"),
    ):
        if value < 1:
            raise ClvitError(f"{what} {value}: must be at least 1")
    if (train_options or {}).get("unseen_rope") == "ignore" and truth != "seen":
        raise ClvitError("--unseen-rope ignore needs --truth seen: only then do the masks leave rope out")
    if presets < 0:
        raise ClvitError(f"preset frames {presets}: must be 0 or more")
    if weights is None and (out / "run" / "state.safetensors").exists():
        raise ClvitError(f"{out}: holds an earlier run; remove it or choose another --out")
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda msg: None)
    t0 = time.perf_counter()
    space = BroadSpace()
    held_out = [FAMILIES[f] for f in families]
    seen = space.without(*held_out)
    data = out / "data"
    say(
        f"[1/3] rendering {train_frames} training and {val_frames} validation frames without "
        f"{', '.join(families)}, and {test_frames} frames of each held-out family at {size[0]}x{size[1]}"
    )
    write_dataset(
        data, [], per_site=train_frames, size=size, seed=seed, progress=progress, spaces={TRAIN_SITE: seen}, truth=truth
    )
    write_dataset(
        data, [], per_site=val_frames, size=size, seed=seed, progress=progress, spaces={VAL_SITE: seen}, truth=truth
    )
    tests = {
        name: space.without(*(FAMILIES[o] for o in families if o != name)).only(FAMILIES[name]) for name in families
    }
    write_dataset(data, [], per_site=test_frames, size=size, seed=seed, progress=progress, spaces=tests, truth=truth)
    preset_sites = list(SITES) if presets else []
    if presets:
        write_dataset(data, preset_sites, per_site=presets, size=size, seed=seed, progress=progress, truth=truth)
        write_dataset(
            out / "preset-test",
            preset_sites,
            per_site=presets,
            size=size,
            seed=seed + 1,
            progress=progress,
            truth=truth,
        )
    render_s = time.perf_counter() - t0

    train_record = None
    if weights is None:
        from ..train import TrainConfig

        config = TrainConfig(
            model=model,
            data=str(data),
            train_sites=[TRAIN_SITE, *preset_sites],
            val_site=VAL_SITE,
            out=str(out / "run"),
            size=tuple(size),
            epochs=epochs,
            batch=batch,
            seed=seed,
            max_minutes=minutes,
            model_kwargs=model_kwargs or {},
            progress=progress,
            **(train_options or {}),
        )
        weights, train_record = _train(config, say)
    say(f"[3/3] scoring {weights} and the classic detector on each family")
    from ..inference import Predictor

    predictor = Predictor.from_weights(weights)
    sites = {name: score_site(data, name, predictor) for name in families}
    sites[VAL_SITE] = score_site(data, VAL_SITE, predictor)
    preset_scores = {name: score_site(out / "preset-test", name, predictor) for name in preset_sites}
    result = {
        "rendered": True,
        "trained_on": None
        if train_record is None
        else f"broad space without {', '.join(families)}"
        + (f", and {presets} frames of each site style ({', '.join(preset_sites)})" if presets else ""),
        "weights": str(weights),
        "model": model,
        "size": list(size),
        "seed": seed,
        "truth": truth,
        "frames": {"train": train_frames, "val": val_frames, "test_per_family": test_frames},
        "training": train_record,
        "families": {name: {"definition": _definition(FAMILIES[name]), **sites[name]} for name in families},
        "in_distribution": sites[VAL_SITE],
        "presets": preset_scores,
        "render_seconds": round(render_s, 1),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    write_json(out / "generalise.json", result)
    write_text(out / "generalise.md", generalise_markdown(result))
    return result


def _train(cfg, say) -> tuple[Path, dict]:
    """Train by `cfg`; returns the best checkpoint and what the report says about the training."""
    from ..train import train

    say(
        f"[2/3] training {cfg.model} for {cfg.epochs} epochs"
        + (f" (at most {cfg.max_minutes:g} min)" if cfg.max_minutes else "")
    )
    result = train(cfg)
    last = result.history[-1] if result.history else {}
    used = cfg.resolved()
    return result.best, {
        "epochs": last.get("epoch"),
        "steps": last.get("step"),
        "minutes": round(last.get("seconds", 0.0) / 60, 2),
        "recipe": used.recipe,
        "augment": used.augment,
        "lambda_thin": used.lambda_thin,
        "unseen_rope": used.unseen_rope,
    }


def score_site(data: Path, site: str, predictor) -> dict:
    """A `Predictor` and the classic detector on the same frames of one site of DATA."""
    from ..data.dataset import find_samples
    from ..data.synth.writer import read_rope
    from ..lines import detect_lines
    from .demo import classic_caveline_mask

    scores = {"model": SegmentationScores(), "classic": SegmentationScores()}
    errors = {"model": LineErrors(), "classic": LineErrors()}
    samples = find_samples(data, [site])
    for sample in samples:
        image, true = read_image(sample.image), read_mask(sample.mask)
        rope = read_rope(sample.mask, true.shape)
        # The line's geometry is the rope's, where it is known beyond what can be seen.
        true_line = detect_lines(true if rope is None else rope).dominant
        for name, pred in (("model", predictor.mask(image)), ("classic", classic_caveline_mask(image))):
            scores[name].update(pred, true, rope)
            errors[name].update(pred, true_line)
    return {
        "frames": len(samples),
        **{name: {**_pick(scores[name].result()), **errors[name].result()} for name in scores},
    }


def _pick(metrics: dict) -> dict:
    return {k: round(metrics[k], 4) for k in ("iou", "f1", "tolerance_f1", "mean_iou")}


def _definition(family) -> dict:
    return {k: list(v) for k, v in vars(family).items() if v is not None}


def _fmt(value, digits=3) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def generalise_markdown(result: dict) -> str:
    rows = [("held-out " + name, entry) for name, entry in result["families"].items()]
    rows.append(("in distribution (val)", result["in_distribution"]))
    rows += [("site style " + name, entry) for name, entry in result.get("presets", {}).items()]
    trained = result["trained_on"] or "an existing checkpoint (" + result["weights"] + ")"
    lines = [
        "# Generalisation to held-out looks (rendered data)",
        "",
        (
            f"Model `{result['model']}` trained on {trained}; tested on each held-out family at "
            f"{result['size'][0]}x{result['size'][1]}, next to the classic detector (top-hat + Otsu) "
            "on the same frames. "
            "All frames are rendered (clvit synth, broad space); no real footage."
            + (
                " Masks mark only the rope a person can see (`--truth seen`): recall is judged against that, "
                "precision against the whole rope."
                if result.get("truth") == "seen"
                else ""
            )
        ),
        "",
        (
            "| family | frames | IoU model | IoU classic | tol-F1 model | tol-F1 classic | angle err model (deg) | "
            "angle err classic | offset err model (px) | offset err classic | line found model | line found classic |"
        ),
        "|" + "---|" * 12,
    ]
    for label, entry in rows:
        m, c = entry["model"], entry["classic"]
        lines.append(
            f"| {label} | {entry['frames']} | {_fmt(m['iou'])} | {_fmt(c['iou'])} | {_fmt(m['tolerance_f1'])} | "
            f"{_fmt(c['tolerance_f1'])} | {_fmt(m['angle_error_deg_median'], 1)} | "
            f"{_fmt(c['angle_error_deg_median'], 1)} | {_fmt(m['offset_error_px_median'], 1)} | "
            f"{_fmt(c['offset_error_px_median'], 1)} | {_fmt(m['line_found'], 2)} | {_fmt(c['line_found'], 2)} |"
        )
    lines += ["", "Families: " + "; ".join(f"{n} = {e['definition']}" for n, e in result["families"].items()), ""]
    return "\n".join(lines)


__all__ = ["DEFAULT_FAMILIES", "LineErrors", "dominant_line_error", "generalise", "generalise_markdown"]
