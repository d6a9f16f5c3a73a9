import numpy as np
import pytest

from clvit.metrics import SegmentationScores, mask_iou, within_px


def masks(shape, *rects):
    m = np.zeros(shape, np.uint8)
    for y0, y1, x0, x1 in rects:
        m[y0:y1, x0:x1] = 1
    return m


def test_hand_computed_pixel_counts():
    true = masks((10, 10), (0, 10, 4, 6))  # 20 px vertical band, x = 4..5
    pred = masks((10, 10), (0, 10, 5, 8))  # 30 px, x = 5..7: TP 10, FP 20, FN 10
    s = SegmentationScores(tolerance_px=2)
    assert s.update(pred, true) == pytest.approx(10 / 40)
    r = s.result()
    assert r["iou"] == pytest.approx(10 / 40)
    assert r["precision"] == pytest.approx(10 / 30)
    assert r["recall"] == pytest.approx(10 / 20)
    assert r["f1"] == pytest.approx(20 / 50)
    # within 2 px of the truth (x = 2..7): all predicted pixels; truth within 2 px of prediction: all
    assert r["tolerance_precision"] == pytest.approx(1.0)
    assert r["tolerance_recall"] == pytest.approx(1.0)
    assert r["tolerance_f1"] == pytest.approx(1.0)


def test_aggregate_differs_from_mean_per_image():
    s = SegmentationScores()
    s.update(masks((4, 4), (0, 4, 0, 4)), masks((4, 4), (0, 4, 0, 4)))  # 16/16 -> 1.0
    s.update(masks((4, 4), (0, 1, 0, 1)), masks((4, 4), (0, 1, 0, 2)))  # 1/2 -> 0.5
    r = s.result()
    assert r["mean_iou"] == pytest.approx(0.75)
    assert r["iou"] == pytest.approx(17 / 18)
    assert r["images"] == 2


def test_tolerance_counts_a_one_pixel_shift_as_found():
    true = masks((20, 20), (0, 20, 8, 11))
    shifted = masks((20, 20), (0, 20, 9, 12))
    far = masks((20, 20), (0, 20, 15, 18))
    near, away = SegmentationScores(), SegmentationScores()
    near.update(shifted, true)
    away.update(far, true)
    assert near.result()["iou"] == pytest.approx(0.5)
    assert near.result()["tolerance_f1"] == pytest.approx(1.0)
    assert away.result()["tolerance_f1"] == pytest.approx(0.0)


def test_empty_cases():
    empty = np.zeros((5, 5), np.uint8)
    assert mask_iou(empty, empty) == 1.0
    s = SegmentationScores()
    s.update(empty, masks((5, 5), (0, 1, 0, 1)))
    assert s.result()["iou"] == 0.0 and s.result()["precision"] == 0.0
    assert not within_px(empty, 2).any()
    with pytest.raises(ValueError):
        s.update(np.zeros((3, 3)), np.zeros((4, 4)))
