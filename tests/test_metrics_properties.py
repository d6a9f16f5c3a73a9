"""Metrics against hand counts on diagonal and scattered pixels, and against a brute-force
reference on random masks.

The reference below measures the Euclidean distance from every pixel to every pixel of the other
mask by broadcasting, with no distance transform: slow, obvious and independent of
`clvit.metrics`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from clvit.metrics import SegmentationScores, mask_iou, within_px


def pixels(shape, *yx):
    m = np.zeros(shape, np.uint8)
    for y, x in yx:
        m[y, x] = 1
    return m


def brute_within_px(mask: np.ndarray, tolerance_px: float) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    if len(ys) == 0:
        return np.zeros(mask.shape, bool)
    gy, gx = np.mgrid[: mask.shape[0], : mask.shape[1]]
    d2 = (gy[..., None] - ys) ** 2 + (gx[..., None] - xs) ** 2
    return np.sqrt(d2.min(axis=-1)) <= tolerance_px


def brute_scores(pairs, tolerance_px):
    """Every number of SegmentationScores.result(), from the definitions in its docstring."""
    tp = fp = fn = pred_ok = pred_n = true_found = true_n = 0
    ious = []
    for p, t in pairs:
        p, t = p.astype(bool), t.astype(bool)
        tp += (p & t).sum()
        fp += (p & ~t).sum()
        fn += (~p & t).sum()
        pred_ok += (p & brute_within_px(t, tolerance_px)).sum()
        true_found += (t & brute_within_px(p, tolerance_px)).sum()
        pred_n, true_n = pred_n + p.sum(), true_n + t.sum()
        union = (p | t).sum()
        ious.append((p & t).sum() / union if union else 1.0)
    empty = tp + fp + fn == 0

    def ratio(a, b):
        return a / b if b else (1.0 if empty else 0.0)

    tol_p, tol_r = ratio(pred_ok, pred_n), ratio(true_found, true_n)
    return {
        "iou": ratio(tp, tp + fp + fn),
        "precision": ratio(tp, tp + fp),
        "recall": ratio(tp, tp + fn),
        "f1": ratio(2 * tp, 2 * tp + fp + fn),
        "mean_iou": float(np.mean(ious)),
        "tolerance_px": tolerance_px,
        "tolerance_precision": tol_p,
        "tolerance_recall": tol_r,
        "tolerance_f1": ratio(2 * tol_p * tol_r, tol_p + tol_r),
        "images": len(pairs),
    }


# --- hand counts ----------------------------------------------------------------------


def test_diagonal_shifted_by_two_columns_is_found_only_through_the_euclidean_diagonal():
    """Truth (i, i), prediction (i, i + 2), i = 0..9, tolerance 1.5 px.

    A predicted pixel (r, r + 2) is sqrt(2) = 1.41 px from the true pixel (r + 1, r + 1), which
    exists for r <= 8: 9 of 10 are correct; (9, 11) is 2 px from (9, 9), too far. Likewise the
    true pixel (k, k) is sqrt(2) from the predicted (k - 1, k + 1) for k >= 1: 9 of 10 found.
    In city-block distance every pair is >= 2 px apart: nothing would be within 1.5 px.
    No pixel coincides: IoU 0."""
    truth = pixels((12, 12), *[(i, i) for i in range(10)])
    pred = pixels((12, 12), *[(i, i + 2) for i in range(10)])
    s = SegmentationScores(tolerance_px=1.5)
    assert s.update(pred, truth) == 0.0
    r = s.result()
    assert r["iou"] == 0.0 and r["precision"] == 0.0 and r["recall"] == 0.0 and r["f1"] == 0.0
    assert r["tolerance_precision"] == pytest.approx(0.9)
    assert r["tolerance_recall"] == pytest.approx(0.9)
    assert r["tolerance_f1"] == pytest.approx(0.9)


def test_scattered_pixels_hand_counted():
    """Truth {(5,5), (5,4), (5,3)}, prediction {(5,6), (6,6), (5,9), (0,0)}, tolerance 1.5 px.

    Predicted pixels within 1.5 px of the truth: (5,6) at 1 from (5,5), (6,6) at sqrt 2 from
    (5,5); (5,9) is 4 away, (0,0) far -> tolerance precision 2/4. True pixels within 1.5 px of
    the prediction: (5,5) (1 from (5,6)); (5,4) is 2 from (5,6) and sqrt 5 from (6,6), (5,3)
    further -> tolerance recall 1/3. F1 = 2 (1/2)(1/3) / (1/2 + 1/3) = 0.4 (the arithmetic
    mean would be 5/12). No pixel coincides."""
    truth = pixels((11, 11), (5, 5), (5, 4), (5, 3))
    pred = pixels((11, 11), (5, 6), (6, 6), (5, 9), (0, 0))
    s = SegmentationScores(tolerance_px=1.5)
    s.update(pred, truth)
    r = s.result()
    assert r["tolerance_precision"] == pytest.approx(0.5)
    assert r["tolerance_recall"] == pytest.approx(1 / 3)
    assert r["tolerance_f1"] == pytest.approx(0.4)
    assert r["tolerance_px"] == 1.5


@pytest.mark.parametrize("dy,dx,inside", [(0, 2, True), (1, 1, True), (1, 2, False), (2, 2, False), (0, 3, False)])
def test_within_px_is_euclidean_at_the_default_two_pixels(dy, dx, inside):
    """One pixel at (6, 6); at the default tolerance of 2 px the pixel (6 + dy, 6 + dx) is inside
    when dy^2 + dx^2 <= 4: (0,2) and (1,1) are, (1,2) (sqrt 5; chessboard 2) and (2,2) (sqrt 8;
    chessboard 2) are not, nor is (0,3)."""
    truth = pixels((13, 13), (6, 6))
    assert bool(within_px(truth, 2.0)[6 + dy, 6 + dx]) is inside
    s = SegmentationScores()  # default tolerance: 2 px
    s.update(pixels((13, 13), (6 + dy, 6 + dx)), truth)
    assert s.result()["tolerance_precision"] == (1.0 if inside else 0.0)
    assert s.result()["tolerance_px"] == 2.0


def test_within_px_of_an_empty_mask_is_an_all_false_mask_of_its_shape():
    out = within_px(np.zeros((3, 4), np.uint8), 2.0)
    assert out.shape == (3, 4) and out.dtype == bool and not out.any()


def test_counts_accumulate_over_images():
    """Two images whose counts differ, so each counter must add, not overwrite.
    Image 1: truth 3 px, prediction 4 px (2 on the truth, 1 at 1 px, 1 far).
    Image 2: truth 2 px, prediction 1 px on the truth."""
    t1 = pixels((9, 9), (4, 2), (4, 3), (4, 4))
    p1 = pixels((9, 9), (4, 2), (4, 3), (5, 4), (0, 8))
    t2 = pixels((9, 9), (1, 1), (7, 7))
    p2 = pixels((9, 9), (1, 1))
    s = SegmentationScores(tolerance_px=1.0)
    assert s.update(p1, t1) == pytest.approx(2 / 5)
    assert s.update(p2, t2) == pytest.approx(1 / 2)
    r = s.result()
    # TP 2 + 1, FP 2 + 0, FN 1 + 1
    assert r["iou"] == pytest.approx(3 / 7)
    assert r["precision"] == pytest.approx(3 / 5)
    assert r["recall"] == pytest.approx(3 / 5)
    assert r["f1"] == pytest.approx(6 / 10)
    assert r["mean_iou"] == pytest.approx((2 / 5 + 1 / 2) / 2)
    # within 1 px: predictions 3 of 4 + 1 of 1; truth found 3 of 3 + 1 of 2
    assert r["tolerance_precision"] == pytest.approx(4 / 5)
    assert r["tolerance_recall"] == pytest.approx(4 / 5)
    assert r["images"] == 2


def test_a_set_without_any_caveline_scores_one_everywhere_and_no_images_score_mean_zero():
    empty = np.zeros((4, 4), np.uint8)
    s = SegmentationScores()
    s.update(empty, empty)
    s.update(empty, empty)
    r = s.result()
    for key in (
        "iou",
        "precision",
        "recall",
        "f1",
        "mean_iou",
        "tolerance_precision",
        "tolerance_recall",
        "tolerance_f1",
    ):
        assert r[key] == 1.0, key
    fresh = SegmentationScores().result()
    assert fresh["mean_iou"] == 0.0 and fresh["images"] == 0


def test_nothing_predicted_on_a_set_with_caveline_scores_zero():
    truth = pixels((4, 4), (1, 1))
    s = SegmentationScores()
    s.update(np.zeros((4, 4), np.uint8), truth)
    r = s.result()
    for key in ("iou", "precision", "recall", "f1", "tolerance_precision", "tolerance_recall", "tolerance_f1"):
        assert r[key] == 0.0, key


def test_size_mismatch_names_both_shapes():
    with pytest.raises(ValueError, match=r"\(3, 3\).*\(4, 4\)"):
        SegmentationScores().update(np.zeros((3, 3)), np.zeros((4, 4)))
    with pytest.raises(ValueError, match=r"rope \(4, 4\) and truth \(3, 3\)"):
        SegmentationScores().update(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((4, 4)))


# --- properties -----------------------------------------------------------------------


@st.composite
def mask_pairs(draw):
    shape = draw(st.tuples(st.integers(1, 9), st.integers(1, 9)))
    pair = arrays(np.uint8, shape, elements=st.sampled_from([0, 0, 0, 1]))
    return draw(pair), draw(pair)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(mask_pairs(), min_size=1, max_size=3), st.sampled_from([0.0, 1.0, 1.5, 2.0, math.sqrt(5), 3.5]))
def test_scores_equal_the_brute_force_reference(pairs, tolerance_px):
    pairs = [(p, t) for p, t in pairs if p.shape == t.shape]
    s = SegmentationScores(tolerance_px=tolerance_px)
    for p, t in pairs:
        s.update(p, t)
    got, want = s.result(), brute_scores(pairs, tolerance_px)
    assert set(got) == set(want)
    for key in want:
        assert got[key] == pytest.approx(want[key], abs=1e-12), key


@settings(max_examples=60, deadline=None, derandomize=True)
@given(mask_pairs(), st.sampled_from([1.0, 2.0, 3.0]))
def test_symmetric_and_bounded(pair, tolerance_px):
    """IoU, F1 and tolerance F1 do not care which mask is the truth; precision and recall swap;
    every ratio lies in [0, 1], and F1 lies between min(P, R) and max(P, R)."""
    p, t = pair
    a, b = SegmentationScores(tolerance_px), SegmentationScores(tolerance_px)
    a.update(p, t)
    b.update(t, p)
    ra, rb = a.result(), b.result()
    assert mask_iou(p, t) == mask_iou(t, p)
    for key in ("iou", "f1", "mean_iou", "tolerance_f1"):
        assert ra[key] == pytest.approx(rb[key]), key
    assert ra["precision"] == pytest.approx(rb["recall"])
    assert ra["tolerance_precision"] == pytest.approx(rb["tolerance_recall"])
    for key in (
        "iou",
        "precision",
        "recall",
        "f1",
        "mean_iou",
        "tolerance_precision",
        "tolerance_recall",
        "tolerance_f1",
    ):
        assert 0.0 <= ra[key] <= 1.0, key
    for f1, pr, rc in (
        (ra["f1"], ra["precision"], ra["recall"]),
        (ra["tolerance_f1"], ra["tolerance_precision"], ra["tolerance_recall"]),
    ):
        assert min(pr, rc) - 1e-12 <= f1 <= max(pr, rc) + 1e-12
    # the tolerance only forgives: it never scores below the exact pixel counts
    assert ra["tolerance_precision"] >= ra["precision"] - 1e-12
    assert ra["tolerance_recall"] >= ra["recall"] - 1e-12
    assert ra["iou"] <= ra["f1"] + 1e-12  # IoU = F1 / (2 - F1)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(mask_pairs(), st.sampled_from([1.0, 2.0, math.sqrt(5)]), st.data())
def test_a_rope_beside_the_seen_truth_changes_only_the_tolerance_precision(pair, tolerance_px, data):
    """update(pred, seen, rope): tolerance precision is the share of predicted pixels within the
    tolerance of the rope (brute force), every other number is that of (pred, seen) alone."""
    p, seen = pair
    rope = seen | data.draw(arrays(np.uint8, seen.shape, elements=st.sampled_from([0, 0, 1])))
    s = SegmentationScores(tolerance_px=tolerance_px)
    s.update(p, seen, rope)
    got, plain = s.result(), brute_scores([(p, seen)], tolerance_px)
    n = p.astype(bool).sum()
    empty = not p.any() and not seen.any()
    want_p = (p.astype(bool) & brute_within_px(rope, tolerance_px)).sum() / n if n else (1.0 if empty else 0.0)
    assert got["tolerance_precision"] == pytest.approx(want_p, abs=1e-12)
    for key in ("iou", "precision", "recall", "tolerance_recall", "mean_iou"):
        assert got[key] == pytest.approx(plain[key], abs=1e-12), key
    tol_r = plain["tolerance_recall"]
    want_f1 = 2 * want_p * tol_r / (want_p + tol_r) if want_p + tol_r else (1.0 if empty else 0.0)
    assert got["tolerance_f1"] == pytest.approx(want_f1, abs=1e-12)
