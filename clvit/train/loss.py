"""The training loss of every model: λ_CE·BCE + λ_D·Dice (paper Eq. 1-3), plus optional
thin-structure terms (`lambda_thin`) so that a model is paid for finding all of a thin line
rather than most of the pixels of a thick one:

1. `soft_skeleton`: a differentiable skeleton (Shit et al., clDice, CVPR 2021): repeatedly erode
   (min-pool) and keep what an opening (erode, then dilate) removes. A line one pixel wide is its
   own skeleton; a bar five pixels wide keeps about its middle row.
2. `skeleton_recall_loss` (Kirchhoff et al., Skeleton Recall, ECCV 2024): 1 - the share of the
   true mask's skeleton that the prediction covers. It costs one skeleton of the target (no
   gradient) and rewards unbroken lines; it says nothing about false positives, which BCE and
   Dice already punish.
3. `cldice_loss`: 1 - the harmonic mean of topology precision (the predicted skeleton inside the
   true mask) and topology sensitivity (the true skeleton inside the prediction).

All take logits and {0, 1} targets of shape (N, 1, H, W) and return one value per image.
Hand-worked: a perfect prediction of a 1 px line scores 0 in both; predicting nothing scores 1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def caveline_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor | None = None,
    lambda_ce: float = 1.0,
    lambda_dice: float = 1.0,
    smooth: float = 1.0,
    lambda_thin: float = 0.0,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """λ_CE·BCE + λ_D·Dice per image, then averaged with per-sample weights.

    Dice = 1 - (2Σyŷ + s) / (Σy² + Σŷ² + s); the smoothing s makes an empty mask predicted empty
    cost nothing instead of 0/0. Worked example: one 2x2 image, logits 0 (ŷ = 0.5 everywhere),
    one true pixel: BCE = ln 2 ≈ 0.693, Dice = 1 - (2·0.5 + 1) / (1 + 4·0.25 + 1) = 1/3.

    `valid` (N, 1, H, W) in {0, 1}: pixels at 0 (rope nobody can see) count in neither term; BCE
    is the mean over the valid pixels. In the example with one of the three background pixels
    not valid: BCE = ln 2 again, Dice = 1 - 2 / (1 + 3·0.25 + 1) = 3/11.
    """
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p = torch.sigmoid(logits)
    if valid is None:
        bce = bce.mean(dim=(1, 2, 3))
    else:  # an ignored pixel is neither predicted nor true
        valid = valid.float()
        bce = (bce * valid).sum(dim=(1, 2, 3)) / valid.sum(dim=(1, 2, 3)).clamp_min(1)
        p, target = p * valid, target * valid
    inter = (p * target).sum(dim=(1, 2, 3))
    dice = 1 - (2 * inter + smooth) / ((target**2).sum(dim=(1, 2, 3)) + (p**2).sum(dim=(1, 2, 3)) + smooth)
    per_image = lambda_ce * bce + lambda_dice * dice
    if lambda_thin:  # pays for every part of a thin line found, not for most pixels of a thick one
        per_image = per_image + lambda_thin * skeleton_recall_loss(logits, target)
    if weight is None:
        return per_image.mean()
    return (per_image * weight).sum() / weight.sum().clamp_min(1e-8)


def _erode(x: torch.Tensor) -> torch.Tensor:
    # a plus-shaped minimum: erosion that does not eat diagonal lines faster than straight ones
    return torch.minimum(-F.max_pool2d(-x, (3, 1), 1, (1, 0)), -F.max_pool2d(-x, (1, 3), 1, (0, 1)))


def _dilate(x: torch.Tensor) -> torch.Tensor:
    return F.max_pool2d(x, 3, 1, 1)


def soft_skeleton(x: torch.Tensor, iterations: int = 5) -> torch.Tensor:
    """Soft skeleton of probabilities `x` (N, 1, H, W) in [0, 1]; `iterations` ~ the half-width in
    px of the thickest structure to thin."""
    skeleton = F.relu(x - _dilate(_erode(x)))
    for _ in range(iterations):
        x = _erode(x)
        delta = F.relu(x - _dilate(_erode(x)))
        skeleton = skeleton + F.relu(delta - skeleton * delta)
    return skeleton


def skeleton_recall_loss(
    logits: torch.Tensor, target: torch.Tensor, iterations: int = 5, smooth: float = 1.0
) -> torch.Tensor:
    """1 - (Σ p·skel(t) + s) / (Σ skel(t) + s), per image; an image without caveline costs 0."""
    with torch.no_grad():
        skeleton = soft_skeleton(target.float(), iterations)
    p = torch.sigmoid(logits)
    covered = (p * skeleton).sum(dim=(1, 2, 3))
    return 1 - (covered + smooth) / (skeleton.sum(dim=(1, 2, 3)) + smooth)


def cldice_loss(logits: torch.Tensor, target: torch.Tensor, iterations: int = 5, smooth: float = 1.0) -> torch.Tensor:
    """1 - 2·Tprec·Tsens / (Tprec + Tsens), per image."""
    p, t = torch.sigmoid(logits), target.float()
    skeleton_p, skeleton_t = soft_skeleton(p, iterations), soft_skeleton(t, iterations)
    precision = ((skeleton_p * t).sum(dim=(1, 2, 3)) + smooth) / (skeleton_p.sum(dim=(1, 2, 3)) + smooth)
    sensitivity = ((skeleton_t * p).sum(dim=(1, 2, 3)) + smooth) / (skeleton_t.sum(dim=(1, 2, 3)) + smooth)
    return 1 - 2 * precision * sensitivity / (precision + sensitivity)


THIN_LOSSES = {"skeleton_recall": skeleton_recall_loss, "cldice": cldice_loss}
