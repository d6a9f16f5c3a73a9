"""The optimiser a recipe names and its learning-rate schedule."""

from __future__ import annotations

import math

import torch


def make_optimizer(name: str, params, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    """`rmsprop` (the paper's, momentum 0.9) or `adamw`."""
    if name == "rmsprop":
        return torch.optim.RMSprop(params, lr=lr, momentum=0.9, weight_decay=weight_decay)
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def lr_factor(step: int, total: int, schedule: str, warmup: int = 20, time_share: float = 0.0) -> float:
    """The share of the base learning rate at optimiser step `step` of `total`.

    `constant`: 1. `cosine`: a linear warm-up over `warmup` steps, then a cosine from 1 down to
    0.02 at the last step; `time_share` (elapsed / --max-minutes) lets a time-limited run finish
    its decay when its time, not its epochs, runs out. E.g. warmup 20, total 120: step 0 -> 0.05,
    step 19 -> 1.0, step 70 (half-way) -> 0.02 + 0.98 * 0.5 = 0.51, step 120 -> 0.02.
    """
    if schedule == "constant":
        return 1.0
    if step < warmup:
        return (step + 1) / warmup
    progress = min(max((step - warmup) / max(total - warmup, 1), time_share), 1.0)
    return 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * progress))
