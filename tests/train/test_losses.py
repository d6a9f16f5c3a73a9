"""Thin-structure losses: skeletons of hand-drawn shapes, and what each loss pays for."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from clvit.train.loss import cldice_loss, skeleton_recall_loss, soft_skeleton


def _mask(draw, shape=(40, 60)) -> torch.Tensor:
    m = np.zeros(shape, np.uint8)
    draw(m)
    return torch.from_numpy(m).float()[None, None]


def _logits(mask: torch.Tensor) -> torch.Tensor:
    return (mask * 2 - 1) * 20  # sigmoid: ~1 on the mask, ~0 off it


def test_one_pixel_line_is_its_own_skeleton():
    line = _mask(lambda m: cv2.line(m, (5, 20), (55, 20), 1, 1))
    assert torch.allclose(soft_skeleton(line), line)
    diagonal = _mask(lambda m: cv2.line(m, (5, 5), (35, 35), 1, 1))
    assert torch.allclose(soft_skeleton(diagonal), diagonal)


def test_thick_bar_thins_to_its_middle():
    bar = _mask(lambda m: cv2.rectangle(m, (5, 18), (55, 22), 1, -1))  # rows 18..22
    rows = soft_skeleton(bar)[0, 0, :, 10:50].sum(dim=1)
    assert rows[20] > 0.9 * 40 and rows[18] == 0 and rows[22] == 0 and rows[:17].sum() == 0


@pytest.mark.parametrize("loss", [skeleton_recall_loss, cldice_loss])
def test_perfect_is_free_and_nothing_costs_everything(loss):
    line = _mask(lambda m: cv2.line(m, (5, 20), (55, 30), 1, 2))
    assert loss(_logits(line), line).item() == pytest.approx(0.0, abs=1e-3)
    assert loss(torch.full_like(line, -20.0), line).item() == pytest.approx(1.0, abs=0.05)


def test_broken_line_costs_in_proportion_to_the_gap():
    line = _mask(lambda m: cv2.line(m, (0, 20), (59, 20), 1, 1))
    broken = line.clone()
    broken[..., 15:30] = 0  # a quarter of the line missing
    assert skeleton_recall_loss(_logits(broken), line).item() == pytest.approx(15 / 61, abs=0.03)


def test_recall_ignores_false_positives_but_cldice_does_not():
    line = _mask(lambda m: cv2.line(m, (5, 20), (55, 20), 1, 1))
    with_shadow = line.clone()
    with_shadow[..., 30, 5:56] = 1  # a second, false line as long as the true one
    assert skeleton_recall_loss(_logits(with_shadow), line).item() == pytest.approx(0.0, abs=1e-3)
    # topology precision 1/2, sensitivity 1: 1 - 2 * 0.5 / 1.5 = 1/3
    assert cldice_loss(_logits(with_shadow), line).item() == pytest.approx(1 / 3, abs=0.02)


def test_per_image_and_differentiable():
    line = _mask(lambda m: cv2.line(m, (5, 20), (55, 20), 1, 1))
    target = torch.cat([line, torch.zeros_like(line)])
    logits = torch.zeros_like(target, requires_grad=True)
    values = skeleton_recall_loss(logits, target)
    assert values.shape == (2,) and values[1].item() == pytest.approx(0.0)  # no caveline: nothing to recall
    values.sum().backward()
    assert logits.grad[0].abs().sum() > 0 and logits.grad[1].abs().sum() == 0


def test_training_loss_adds_the_thin_term_when_asked():
    from clvit.train import caveline_loss

    line = _mask(lambda m: cv2.line(m, (5, 20), (55, 20), 1, 1))
    logits = torch.randn_like(line)
    base = caveline_loss(logits, line)
    assert caveline_loss(logits, line, lambda_thin=0.0).item() == pytest.approx(base.item())
    with_thin = caveline_loss(logits, line, lambda_thin=2.0).item()
    assert with_thin == pytest.approx(base.item() + 2.0 * skeleton_recall_loss(logits, line).item(), rel=1e-5)


def test_pixels_not_valid_count_in_neither_term():
    """The docstring's hand-worked 2x2 case: logits 0, one true pixel, one background pixel not valid."""
    from clvit.train.loss import caveline_loss

    logits = torch.zeros(1, 1, 2, 2)
    target = torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]])
    valid = torch.tensor([[[[1.0, 1.0], [1.0, 0.0]]]])
    assert caveline_loss(logits, target, lambda_dice=0, valid=valid).item() == pytest.approx(np.log(2))
    assert caveline_loss(logits, target, lambda_ce=0, valid=valid).item() == pytest.approx(3 / 11)
    assert caveline_loss(logits, target, lambda_ce=0).item() == pytest.approx(1 / 3)  # all valid: as before
    # whatever is predicted on an ignored pixel costs nothing: only the valid ones move the loss
    wild = logits.clone()
    wild[0, 0, 1, 1] = 30.0
    assert caveline_loss(wild, target, valid=valid).item() == pytest.approx(
        caveline_loss(logits, target, valid=valid).item()
    )
    assert caveline_loss(wild, target).item() > caveline_loss(logits, target).item() + 1
