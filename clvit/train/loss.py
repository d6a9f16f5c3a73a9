"""The training loss of every model: λ_CE·BCE + λ_D·Dice (paper Eq. 1-3)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..losses import skeleton_recall_loss


def caveline_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None,
                  lambda_ce: float = 1.0, lambda_dice: float = 1.0, smooth: float = 1.0,
                  lambda_thin: float = 0.0) -> torch.Tensor:
    """λ_CE·BCE + λ_D·Dice per image, then averaged with per-sample weights.

    Dice = 1 - (2Σyŷ + s) / (Σy² + Σŷ² + s); the smoothing s makes an empty mask predicted empty
    cost nothing instead of 0/0. Worked example: one 2x2 image, logits 0 (ŷ = 0.5 everywhere),
    one true pixel: BCE = ln 2 ≈ 0.693, Dice = 1 - (2·0.5 + 1) / (1 + 4·0.25 + 1) = 1/3.
    """
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean(dim=(1, 2, 3))
    p = torch.sigmoid(logits)
    inter = (p * target).sum(dim=(1, 2, 3))
    dice = 1 - (2 * inter + smooth) / ((target ** 2).sum(dim=(1, 2, 3)) + (p ** 2).sum(dim=(1, 2, 3)) + smooth)
    per_image = lambda_ce * bce + lambda_dice * dice
    if lambda_thin:  # pays for every part of a thin line found, not for most pixels of a thick one
        per_image = per_image + lambda_thin * skeleton_recall_loss(logits, target)
    if weight is None:
        return per_image.mean()
    return (per_image * weight).sum() / weight.sum().clamp_min(1e-8)
