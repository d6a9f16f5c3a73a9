"""The paper's baselines (Table I/II) in the one registry: unet, deeplabv3plus, pan, dpt, emanet.

    >>> import torch
    >>> from clvit.models import create_model
    >>> model = create_model("deeplabv3plus").eval()
    >>> model(torch.zeros(1, 3, 67, 131)).shape
    torch.Size([1, 1, 67, 131])

segmentation_models_pytorch provides DeepLabv3+, PAN and DPT (with a timm hybrid ViT); the
original U-Net and EMANet's head are small enough to write here (EMANet in emanet.py). Every
baseline is wrapped in `PadToStride` (an `AnySizeModel`, as CL-ViT is), so any input size works
even where the architecture needs multiples of its output stride. `pretrained` is a local
.safetensors file of the encoder's weights (timm / torchvision key names), True for the
library's hub, or None.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import ClvitError
from ._pretrained import Pretrained, load_weights_file
from ._registry import register_model
from .base import AnySizeModel
from .emanet import EMANet
from .layers import ConvNormAct


class PadToStride(AnySizeModel):
    """`net` on any input size: reflection-padded (bottom/right) to a multiple of `stride` px,
    the logits cropped back."""

    pad_mode = "reflect"

    def __init__(self, net: nn.Module, stride: int):
        super().__init__()
        self.net = net
        self.output_stride = stride

    def forward_padded(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class OneValueBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d that normalises a single value per channel (a globally pooled map of a batch
    of one) with its running statistics instead of raising: DeepLabv3+'s and PAN's image-pooling
    branches see exactly that whenever the last batch of an epoch holds one frame."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.shape[0] * x.shape[2] * x.shape[3] == 1:
            return F.batch_norm(
                x, self.running_mean, self.running_var, self.weight, self.bias, training=False, eps=self.eps
            )
        return super().forward(x)


def allow_batches_of_one(net: nn.Module) -> nn.Module:
    """Replace every BatchNorm2d of `net` by OneValueBatchNorm2d (same state dict)."""
    for parent in list(net.modules()):
        for child_name, child in parent.named_children():
            if type(child) is nn.BatchNorm2d:
                safe = OneValueBatchNorm2d(child.num_features, child.eps, child.momentum)
                safe.load_state_dict(child.state_dict())
                setattr(parent, child_name, safe)
    return net


class DoubleConv(nn.Sequential):
    """(3x3 conv -> BN -> ReLU) twice: one U-Net level."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(ConvNormAct(in_channels, out_channels, 3), ConvNormAct(out_channels, out_channels, 3))


class UNet(nn.Module):
    """The original U-Net (Ronneberger et al., 2015): four 2x2 max-pool levels of double 3x3 convs
    (64-128-256-512-1024 channels), 2x2 transposed-conv up-sampling, skip concatenation, 1x1 head.

    Two common modernisations of the paper's network: 'same' padding (output size = input size,
    no cropping of skips) and batch norm after each conv. Input sides must divide by 16.
    """

    def __init__(self, in_channels: int = 3, widths: tuple[int, ...] = (64, 128, 256, 512, 1024)):
        super().__init__()
        self.down = nn.ModuleList(
            [DoubleConv(c_in, c_out) for c_in, c_out in zip((in_channels,) + widths[:-1], widths, strict=True)]
        )
        self.up = nn.ModuleList([nn.ConvTranspose2d(c, c // 2, 2, stride=2) for c in widths[:0:-1]])
        self.up_convs = nn.ModuleList([DoubleConv(c, c // 2) for c in widths[:0:-1]])
        self.head = nn.Conv2d(widths[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, block in enumerate(self.down):
            x = block(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        for up, conv, skip in zip(self.up, self.up_convs, reversed(skips[:-1]), strict=True):
            x = conv(torch.cat([skip, up(x)], dim=1))
        return self.head(x)


def _smp_encoder_weights(pretrained: Pretrained) -> str | None:
    return "imagenet" if pretrained is True else None


@register_model
def unet(pretrained: Pretrained = None, **kwargs: Any) -> PadToStride:
    """Original U-Net, 31.0 M parameters (paper: 124.2 MB fp32). No ImageNet weights exist for
    it: `pretrained=PATH` loads a whole U-Net state dict (e.g. from an earlier run)."""
    if pretrained is True:
        raise ClvitError(
            "unet: there are no hub weights for the original U-Net; pass a local .safetensors file or none"
        )
    net = UNet(**kwargs)
    load_weights_file(net, pretrained)
    return PadToStride(net, 16)


@register_model
def deeplabv3plus(pretrained: Pretrained = None, **kwargs: Any) -> PadToStride:
    """DeepLabv3+ with a ResNet-50 encoder at output stride 16 (smp), 26.7 M parameters (paper: 105 MB)."""
    import segmentation_models_pytorch as smp

    kwargs = {"encoder_name": "resnet50", "classes": 1, **kwargs}
    net = smp.DeepLabV3Plus(encoder_weights=_smp_encoder_weights(pretrained), **kwargs)
    load_weights_file(net.encoder, pretrained)
    return PadToStride(allow_batches_of_one(net), 16)


@register_model
def pan(pretrained: Pretrained = None, **kwargs: Any) -> PadToStride:
    """Pyramid Attention Network with a ResNet-50 encoder (smp), 24.3 M parameters. Its feature
    pyramid attention halves the stride-16 map three more times, hence padding to 128 px."""
    import segmentation_models_pytorch as smp

    kwargs = {"encoder_name": "resnet50", "classes": 1, **kwargs}
    net = smp.PAN(encoder_weights=_smp_encoder_weights(pretrained), **kwargs)
    load_weights_file(net.encoder, pretrained)
    return PadToStride(allow_batches_of_one(net), 128)


@register_model
def dpt(pretrained: Pretrained = None, **kwargs: Any) -> PadToStride:
    """DPT-Hybrid: timm's ViT-B/16 on a ResNet-50 stem ('vit_base_r50_s16_384', 12 transformer
    layers) with smp's DPT decoder, 134.2 M parameters (paper: 496.2 MB = 124 M). The position
    embeddings are resized to each input's token grid (dynamic_img_size)."""
    import segmentation_models_pytorch as smp

    kwargs = {"encoder_name": "tu-vit_base_r50_s16_384", "classes": 1, "dynamic_img_size": True, **kwargs}
    net = smp.DPT(encoder_weights=_smp_encoder_weights(pretrained), **kwargs)
    load_weights_file(net.encoder.model, pretrained)  # the timm ViT itself, so timm key names match
    return PadToStride(net, 32)


@register_model
def emanet(pretrained: Pretrained = None, **kwargs: Any) -> PadToStride:
    """EMANet: dilated ResNet-101 (stride 8, timm) + EM attention head, 53.6 M parameters."""
    return PadToStride(EMANet(pretrained=pretrained, **kwargs), 8)
