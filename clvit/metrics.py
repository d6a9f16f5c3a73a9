"""Caveline metrics, one definition used by eval, training validation, the weak loop and bench.

All numbers are for the caveline class (pixels = 1):

- iou        = TP / (TP + FP + FN), pixels summed over every image of the set ("aggregated").
- precision  = TP / (TP + FP);  recall = TP / (TP + FN);  f1 = 2 TP / (2 TP + FP + FN).
- mean_iou   = the mean over images of each image's own IoU; an image with no caveline in either
               the prediction or the truth counts as IoU 1 (nothing to find, nothing claimed).
- tolerance_f1 (default 2 px): a predicted pixel is correct if a true pixel lies within the
               tolerance (Euclidean), a true pixel is found if a predicted pixel lies within it;
               tolerance_precision/recall are those shares over all pixels, tolerance_f1 their
               harmonic mean. A 3 px line shifted by 1 px scores ~1 here and ~0.5 IoU.
               Where the truth marks only the rope a person can see (`clvit synth --truth
               seen`), `update(..., rope=)` counts a predicted pixel correct near any of the
               rope: a mask that follows the line on into the dark is not wrong.
A ratio whose denominator is 0 is 1.0 when the set holds no caveline at all and none was
predicted, else 0.0.
"""

from __future__ import annotations

import cv2
import numpy as np


def _ratio(num: float, den: float, empty: bool) -> float:
    return float(num / den) if den else (1.0 if empty else 0.0)


def _binary(mask: np.ndarray) -> np.ndarray:
    return np.asarray(mask).astype(bool)


def mask_iou(pred: np.ndarray, true: np.ndarray) -> float:
    """IoU of one predicted mask against one true mask (both empty -> 1.0)."""
    p, t = _binary(pred), _binary(true)
    union = np.logical_or(p, t).sum()
    return _ratio(np.logical_and(p, t).sum(), union, empty=union == 0)


def within_px(mask: np.ndarray, tolerance_px: float) -> np.ndarray:
    """Pixels whose Euclidean distance to the nearest pixel of `mask` is at most tolerance_px."""
    m = _binary(mask)
    if not m.any():
        return np.zeros_like(m)
    distance = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return distance <= tolerance_px


class SegmentationScores:
    """Accumulates pixel counts over a set of (prediction, truth) mask pairs."""

    def __init__(self, tolerance_px: float = 2.0):
        self.tolerance_px = tolerance_px
        self.tp = self.fp = self.fn = 0
        self.tol_pred_ok = self.pred_total = self.tol_true_found = self.true_total = 0
        self.per_image_iou: list[float] = []

    def update(self, pred: np.ndarray, true: np.ndarray, rope: np.ndarray | None = None) -> float:
        """Add one pair (HxW masks, non-zero = caveline); returns that image's IoU. `rope`: the
        whole rope where `true` is the part of it that can be seen (tolerance precision only)."""
        p, t = _binary(pred), _binary(true)
        if p.shape != t.shape:
            raise ValueError(f"prediction {p.shape} and truth {t.shape} differ in size")
        r = t if rope is None else _binary(rope)
        if r.shape != t.shape:
            raise ValueError(f"rope {r.shape} and truth {t.shape} differ in size")
        tp = int(np.logical_and(p, t).sum())
        self.tp += tp
        self.fp += int(p.sum()) - tp
        self.fn += int(t.sum()) - tp
        self.pred_total += int(p.sum())
        self.true_total += int(t.sum())
        self.tol_pred_ok += int(np.logical_and(p, within_px(r, self.tolerance_px)).sum())
        self.tol_true_found += int(np.logical_and(t, within_px(p, self.tolerance_px)).sum())
        iou = mask_iou(p, t)
        self.per_image_iou.append(iou)
        return iou

    def result(self) -> dict:
        empty = self.tp + self.fp + self.fn == 0
        precision = _ratio(self.tp, self.tp + self.fp, empty)
        recall = _ratio(self.tp, self.tp + self.fn, empty)
        tol_p = _ratio(self.tol_pred_ok, self.pred_total, empty)
        tol_r = _ratio(self.tol_true_found, self.true_total, empty)
        return {
            "iou": _ratio(self.tp, self.tp + self.fp + self.fn, empty),
            "precision": precision,
            "recall": recall,
            "f1": _ratio(2 * self.tp, 2 * self.tp + self.fp + self.fn, empty),
            "mean_iou": float(np.mean(self.per_image_iou)) if self.per_image_iou else 0.0,
            "tolerance_px": self.tolerance_px,
            "tolerance_precision": tol_p,
            "tolerance_recall": tol_r,
            "tolerance_f1": _ratio(2 * tol_p * tol_r, tol_p + tol_r, empty),
            "images": len(self.per_image_iou),
        }
