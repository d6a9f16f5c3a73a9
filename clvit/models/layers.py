"""The building blocks the models share: conv-norm-activation and the transformer block.

    >>> import torch
    >>> from clvit.models.layers import ConvNormAct, SeparableConvNormAct, TransformerBlock
    >>> ConvNormAct(3, 8, 3)(torch.zeros(1, 3, 20, 30)).shape
    torch.Size([1, 8, 20, 30])
    >>> SeparableConvNormAct(8, 4)(torch.zeros(1, 8, 20, 30)).shape
    torch.Size([1, 4, 20, 30])
    >>> TransformerBlock(dim=32, heads=4, mlp_dim=64)(torch.zeros(2, 10, 32)).shape
    torch.Size([2, 10, 32])

Every conv-norm(-activation) is a plain `nn.Sequential` whose conv comes right before its batch
norm: that is the pairing `clvit.optimize.fuse_batchnorm` folds for inference.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.ops import Conv2dNormActivation


class ConvNormAct(Conv2dNormActivation):
    """k x k conv (no bias, 'same' padding) -> BatchNorm2d -> activation: torchvision's block with
    the defaults used here. `act=None` leaves the activation out, for a conv-norm whose output is
    summed with another before it is activated."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 1,
        *,
        groups: int = 1,
        dilation: int = 1,
        act: type[nn.Module] | None = nn.ReLU,
    ):
        super().__init__(in_channels, out_channels, kernel_size, groups=groups, dilation=dilation, activation_layer=act)


class SeparableConvNormAct(nn.Sequential):
    """Depthwise 3x3 conv-norm-act, then pointwise 1x1 conv-norm-act (MobileNet's block): a 3x3
    receptive field for 9 + C instead of 9 C multiply-adds per output channel and pixel."""

    def __init__(self, in_channels: int, out_channels: int, act: type[nn.Module] = nn.LeakyReLU):
        super().__init__(
            ConvNormAct(in_channels, in_channels, 3, groups=in_channels, act=act),
            ConvNormAct(in_channels, out_channels, 1, act=act),
        )


class Attention(nn.Module):
    """Multi-head scaled dot-product attention: queries from `x`, keys and values from `context`."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(dim, dim)
        self.key_value = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        q = self.query(x)
        k, v = self.key_value(context).chunk(2, dim=-1)
        q, k, v = (t.unflatten(-1, (self.heads, -1)).transpose(1, 2) for t in (q, k, v))  # B,H,T,D
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).flatten(2))


class TransformerBlock(nn.Module):
    """Attention and a ReLU MLP, each added to its input and then layer-normed (post-norm).

    Post-norm because AdaBins' mini-ViT, and so the paper's refiner, is PyTorch's
    `nn.TransformerEncoderLayer` with its defaults (no dropout here: the refiner trains without).
    `context` (default: x itself) supplies the keys and values, so a block can compute the
    outputs for a few tokens of a sequence alone while they still attend to all of it.
    """

    def __init__(self, dim: int, heads: int, mlp_dim: int):
        super().__init__()
        self.attn = Attention(dim, heads)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_dim), nn.ReLU(), nn.Linear(mlp_dim, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        x = self.norm1(x + self.attn(x, x if context is None else context))
        return self.norm2(x + self.mlp(x))
