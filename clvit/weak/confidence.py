"""How sure the model is of a prediction, and when that is enough to decide without a look.

1. `prediction_score`: confidence in [0, 1] that a probability map is a correct caveline, for
   sorting the review grid and deciding the clear cases; the geometric mean of three shares:
       stability = |p >= 0.75| / |p >= 0.25|   share of the loosely-caveline pixels the model
                                               is sure of (a crisp line: ~1; a smear: small)
       support   = votes of the dominant line / probability mass of the mask (clvit.lines):
                   how much of the prediction one straight caveline explains (splotches and
                   scattered false positives lower it)
       coverage  = length of the dominant line / length of its chord across the frame: how
                   much of the line's way through the picture was found (a caveline rarely
                   stops mid-frame; a short piece means missed parts)
   An empty prediction, or one without a dominant line, scores 0.
2. `calibrate_thresholds`: auto-accept / auto-reject thresholds fitted to an expert's spot
   check, bounded by `wilson_upper` so a handful of lucky verdicts sets none; `auto_verdict`
   applies them.
3. How well the score ranks: `spearman` (against IoU, with ground truth), `verdict_auc`
   (against the expert's verdicts, without).

docs/weak-supervision.md (the confidence score) and BENCHMARKS.md record how well it ranks predictions by
their true IoU on synthetic data.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import ClvitError


# -------------------------------------------------------------------- the score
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
    inside, a, b = cv2.clipLine(
        (0, 0, width, height),
        (round(line["x1"] - reach * dx), round(line["y1"] - reach * dy)),
        (round(line["x2"] + reach * dx), round(line["y2"] + reach * dy)),
    )
    chord = math.hypot(b[0] - a[0], b[1] - a[1]) if inside else length
    return min(1.0, length / max(chord, 1.0))


def dominant_line(probability: np.ndarray) -> dict | None:
    """The dominant line of a probability map as clvit.lines gives it (dict), or None."""
    from ..lines import detect_lines

    result = detect_lines(probability)
    return result.dominant.to_dict() if result.dominant else None


# -------------------------------------------------------------------- deciding by the score
def wilson_upper(wrong: int, n: int, z: float = 1.645) -> float:
    """One-sided 95 % upper bound of an error rate seen as `wrong` of `n` (Wilson score)."""
    if n == 0:
        return 1.0
    p = wrong / n
    centre = p + z * z / (2 * n)
    spread = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return min(1.0, (centre + spread) / (1 + z * z / n))


def calibrate_thresholds(verdicts: list[tuple[float, bool]], max_error: float) -> tuple[float | None, float | None]:
    """Confidence thresholds fitted to expert verdicts [(score, accepted), ...].

    auto_accept: the lowest score such that, of the verdicts on predictions scoring >= it, the
    95 % upper bound of the share rejected is <= `max_error`; auto_reject: the highest
    threshold such that the same bound on the share accepted below it is <= `max_error`.
    The bound, not the share seen, so a handful of lucky verdicts sets no threshold (0 wrong
    of n passes 5 % from n = 52 on, 10 % from n = 25 on). None: no automatic verdicts that side.
    """
    if not 0.0 < max_error < 0.5:
        raise ClvitError(f"--auto-error {max_error}: expected a share in (0, 0.5)")
    ranked = sorted(verdicts, key=lambda v: -v[0])
    auto_accept, wrong = None, 0
    for n, (score, good) in enumerate(ranked, 1):
        wrong += not good
        tie_follows = n < len(ranked) and ranked[n][0] == score  # cut only between distinct scores
        if not tie_follows and wilson_upper(wrong, n) <= max_error:
            auto_accept = score
    rising = ranked[::-1]
    auto_reject, wrong = None, 0
    for n, (score, good) in enumerate(rising, 1):
        wrong += good
        if n == len(rising) or rising[n][0] == score:
            continue
        if wilson_upper(wrong, n) <= max_error:
            auto_reject = (score + rising[n][0]) / 2  # "score < auto_reject" covers exactly these n
    if auto_accept is not None and auto_reject is not None and auto_reject > auto_accept:
        auto_reject = auto_accept
    return auto_accept, auto_reject


def auto_verdict(score: float, auto_accept: float | None, auto_reject: float | None) -> bool | None:
    """True (accept) / False (reject) when the thresholds decide the score, else None."""
    if auto_accept is not None and score >= auto_accept:
        return True
    if auto_reject is not None and score < auto_reject:
        return False
    return None


# -------------------------------------------------------------------- how well it ranks
def verdict_auc(verdicts: list[tuple[float, bool]]) -> float | None:
    """Chance that an accepted prediction scores above a rejected one (ties count half): how
    well the score separates the expert's verdicts. None without both kinds."""
    scores = np.array([s for s, _ in verdicts], dtype=np.float64)
    good = np.array([g for _, g in verdicts], dtype=bool)
    pos, neg = scores[good], scores[~good]
    if not len(pos) or not len(neg):
        return None
    above = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(above / (len(pos) * len(neg)))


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
    return pearson(ranks(a), ranks(b))


def pearson(a, b) -> float | None:
    """Pearson correlation; None when either side is constant or shorter than 2."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(a) < 2 or a.std() == 0 or b.std() == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])
