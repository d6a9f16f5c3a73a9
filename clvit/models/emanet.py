"""EMANet (Li et al., "Expectation-Maximization Attention Networks for Semantic Segmentation",
ICCV 2019): a dilated ResNet-101 (output stride 8) and the EM attention unit (EMAU) as head.

    >>> import torch
    >>> from clvit.models.emanet import EMANet
    >>> EMANet(backbone="resnet18", head_channels=64, bases=8).eval()(torch.zeros(1, 3, 67, 131)).shape
    torch.Size([1, 1, 67, 131])

No well-kept library ships EMANet, so the head is written here; the backbone is timm's.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ._pretrained import Pretrained, feature_channels, timm_backbone
from .layers import ConvNormAct


class EMAU(nn.Module):
    """Expectation-Maximization Attention Unit.

    The C-dim features of N pixels are explained by K bases mu (C x K):
    E-step: responsibilities z = softmax_k(x^T mu) (N x K); M-step: mu = x z / sum_n z, then
    L2-normalised. After a few iterations the features are rebuilt as mu z^T, a low-rank
    (K) reconstruction that drops noise, and added back to the input through a 1x1 conv + BN.

    As in the authors' code the EM iterations run without gradient (back-propagating through
    them is unstable), and in training the bases buffer follows the batch's bases by a moving
    average (momentum 0.9) so the next forward starts from good bases. One change: the final
    E-step is recomputed with gradient, so the input 1x1 conv learns (in the authors' code it
    receives no gradient at all).
    """

    mu: torch.Tensor  # the bases (1,C,K), a buffer

    def __init__(self, channels: int, bases: int = 64, iterations: int = 3, momentum: float = 0.9):
        super().__init__()
        self.iterations = iterations
        self.momentum = momentum
        mu = torch.randn(1, channels, bases) * math.sqrt(2.0 / bases)
        self.register_buffer("mu", F.normalize(mu, dim=1))
        self.conv_in = nn.Conv2d(channels, channels, 1)
        self.conv_out = ConvNormAct(channels, channels, 1, act=None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x
        b, c, h, w = x.shape
        feats = self.conv_in(x).flatten(2)  # B,C,N
        mu = self.mu.expand(b, -1, -1)  # B,C,K
        with torch.no_grad():
            for _ in range(self.iterations):
                z = torch.softmax(feats.transpose(1, 2) @ mu, dim=2)  # B,N,K
                z = z / (1e-6 + z.sum(dim=1, keepdim=True))
                mu = F.normalize(feats @ z, dim=1)
        if self.training:
            with torch.no_grad():
                average = self.momentum * self.mu + (1 - self.momentum) * mu.mean(dim=0, keepdim=True)
                self.mu.copy_(F.normalize(average, dim=1))
        z = torch.softmax(feats.transpose(1, 2) @ mu, dim=2)  # final E-step, with gradient
        rebuilt = F.relu((mu @ z.transpose(1, 2)).view(b, c, h, w))
        return F.relu(self.conv_out(rebuilt) + identity)


class EMANet(nn.Module):
    """Dilated backbone (stride 8) -> 3x3 conv to 512 -> EMAU -> 3x3 conv 256 -> 1x1 logits ->
    bilinear upsampling to the input size. Feed it sizes divisible by 8 (baselines pads)."""

    def __init__(
        self,
        backbone: str = "resnet101",
        pretrained: Pretrained = None,
        head_channels: int = 512,
        bases: int = 64,
        iterations: int = 3,
    ):
        super().__init__()
        self.encoder = timm_backbone(backbone, pretrained, features_only=True, out_indices=(4,), output_stride=8)
        encoder_channels = feature_channels(self.encoder)[-1]
        self.reduce = ConvNormAct(encoder_channels, head_channels, 3)
        self.emau = EMAU(head_channels, bases, iterations)
        self.head = nn.Sequential(
            ConvNormAct(head_channels, 256, 3),
            nn.Dropout2d(0.1),
            nn.Conv2d(256, 1, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = self.encoder(x)[-1]
        logits = self.head(self.emau(self.reduce(feats)))
        return F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)
