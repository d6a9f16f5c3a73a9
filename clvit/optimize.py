"""Inference-only rewrites of a trained model that compute the same function, faster on a CPU.

    >>> import torch
    >>> from clvit.models import create_model
    >>> from clvit.optimize import optimize_for_cpu
    >>> model = optimize_for_cpu(create_model("clvit-light"))
    >>> model(torch.zeros(1, 3, 72, 128)).shape
    torch.Size([1, 1, 72, 128])

- `fuse_batchnorm`: folds every eval-mode batch norm into the conv before it (w' = w g / s,
  b' = (b - mean) g / s + beta), one memory pass less per conv. ONNX Runtime does this by
  itself when it loads an exported model; eager PyTorch does not.
- `optimize_for_cpu`: eval mode, fused batch norms, channels-last weights (oneDNN's fast layout
  for depthwise and 1x1 convs).
- `for_onnx_runtime`: squeeze-excite gates written as ops that ONNX Runtime keeps in its blocked
  (NCHWc) layout; `export_onnx` applies it to every export.

tests/test_speed_equivalence.py checks each against the unchanged model. Why each exists is in
docs/speed.md; what each is worth, and the int8/bf16 measurements, in BENCHMARKS.md.
"""

from __future__ import annotations

import copy
import itertools

import torch
import torch.nn as nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


def fuse_batchnorm(model: nn.Module, inplace: bool = False) -> nn.Module:
    """Fold each BatchNorm2d into the Conv2d registered just before it in the same parent.

    That pairing is how timm's blocks, smp's and ours are written (conv, then its norm, run in
    that order). A timm BatchNormAct2d keeps its activation (and dropout): only the norm goes.
    The model must be in eval mode: training batch norm uses batch statistics, not a fixed
    affine map.
    """
    if model.training:
        raise ValueError("fuse_batchnorm needs an eval-mode model (call .eval() first)")
    model = model if inplace else copy.deepcopy(model)
    for parent in list(model.modules()):
        children = list(parent.named_children())
        for (conv_name, conv), (bn_name, bn) in itertools.pairwise(children):
            if not (
                type(conv) is nn.Conv2d
                and isinstance(bn, nn.BatchNorm2d)
                and bn.track_running_stats
                and conv.out_channels == bn.num_features
            ):
                continue
            setattr(parent, conv_name, fuse_conv_bn_eval(conv, bn))
            setattr(parent, bn_name, _what_follows_the_norm(bn))
    return model


def _what_follows_the_norm(bn: nn.BatchNorm2d) -> nn.Module:
    """What is left of a norm layer once its affine map lives in the conv: timm's BatchNormAct2d
    applies dropout and an activation after the norm; a plain BatchNorm2d leaves nothing."""
    rest = [m for m in (getattr(bn, "drop", None), getattr(bn, "act", None)) if m is not None]
    rest = [m for m in rest if not isinstance(m, nn.Identity)]
    if not rest:
        return nn.Identity()
    return rest[0] if len(rest) == 1 else nn.Sequential(*rest)


def optimize_for_cpu(model: nn.Module, inplace: bool = False) -> nn.Module:
    """`model` (a copy, unless `inplace`) for CPU inference: eval mode, batch norms fused,
    channels-last weights."""
    model = fuse_batchnorm(model.eval(), inplace=inplace)
    return model.to(memory_format=torch.channels_last)


class _BlockedLayoutSqueezeExcite(nn.Module):
    """timm's SqueezeExcite (MobileNetV3, EfficientNet) with the same parameters and outputs.

    timm writes mean -> 1x1 convs -> x * gate. Exported as is, ONNX Runtime leaves its blocked
    layout twice per block (ReduceMean and the broadcast Mul run in plain NCHW), reordering the
    whole feature map out and back. As a global average pool and a multiply by the gate upsampled
    (nearest, so copied) to x's size, every op has a blocked-layout kernel and no reorder is left
    (where the channel count is a multiple of the CPU's block, 16 with AVX-512).
    """

    conv_reduce: nn.Module  # timm's submodules, which this class's forward reuses
    act1: nn.Module
    conv_expand: nn.Module
    gate: nn.Module

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate = self.gate(self.conv_expand(self.act1(self.conv_reduce(nn.functional.adaptive_avg_pool2d(x, 1)))))
        return x * nn.functional.interpolate(gate, size=x.shape[-2:], mode="nearest")


def for_onnx_runtime(model: nn.Module) -> nn.Module:
    """A copy of `model` computing the same function with ops that ONNX Runtime's CPU provider
    runs in its blocked layout (see _BlockedLayoutSqueezeExcite). Meant for export only: eager
    PyTorch broadcasts the gate for free and would pay for the upsampling."""
    from timm.models._efficientnet_blocks import SqueezeExcite

    blocked = type("SqueezeExcite", (_BlockedLayoutSqueezeExcite, SqueezeExcite), {})
    model = copy.deepcopy(model)
    for module in model.modules():
        if type(module) is SqueezeExcite:
            module.__class__ = blocked  # same parameters and buffers, only forward differs
    return model
