"""`clvit eval`: caveline metrics of a checkpoint on dataset sites, at each image's own resolution.

The metric definitions live in clvit.metrics (one definition for the whole package)."""

from __future__ import annotations

from pathlib import Path

from .data.dataset import Sample, find_samples
from .inference import Predictor
from .io import read_image, read_mask
from .metrics import SegmentationScores


def score_predictor(
    predictor: Predictor, samples: list[Sample], progress: bool = False
) -> dict[str, SegmentationScores]:
    """Accumulated scores of `predictor` over `samples` (all with masks): one per site, and "all"."""
    from .progress import progress_bar

    scores = {"all": SegmentationScores()}
    for s in progress_bar(samples, desc="eval", enabled=progress, leave=False, unit="img"):
        pred, true = predictor.mask(read_image(s.image)), read_mask(s.mask)
        scores["all"].update(pred, true)
        scores.setdefault(s.site, SegmentationScores()).update(pred, true)
    return scores


def evaluate_predictor(predictor: Predictor, samples: list[Sample], progress: bool = False) -> dict:
    """Metrics of `predictor` over all `samples` together, see clvit.metrics."""
    return score_predictor(predictor, samples, progress)["all"].result()


def evaluate(
    weights: str | Path,
    data: str | Path,
    sites: list[str],
    runtime: str | None = None,
    threads: int | None = None,
    progress: bool = True,
    precision: str = "auto",
) -> dict:
    """Per-site metrics, and (for several sites) the metrics over all their pixels together."""
    predictor = Predictor.from_weights(weights, runtime=runtime, threads=threads, precision=precision)
    scores = score_predictor(predictor, find_samples(data, sites), progress)
    result = {
        "weights": str(weights),
        "model": predictor.meta.model,
        "runtime": predictor.runtime,
        "precision": predictor.precision,
        "width": predictor.meta.width,
        "height": predictor.meta.height,
        "threshold": predictor.meta.threshold,
        "sites": {site: scores[site].result() for site in sites},
    }
    if len(sites) > 1:
        result["all"] = scores["all"].result()
    return result
