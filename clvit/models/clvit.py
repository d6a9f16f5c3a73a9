"""CL-ViT (paper Sec. III-C): encoder-decoder backbone -> ViT refiner -> conv + upsample.

    >>> import torch
    >>> from clvit.models import create_model
    >>> model = create_model("clvit-light").eval()
    >>> model(torch.zeros(1, 3, 135, 240)).shape
    torch.Size([1, 1, 135, 240])

The file reads top to bottom: decoder blocks, the refiner, the model, registered constructors.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ._pretrained import timm_backbone
from ._registry import register_model


class UpSampleBN(nn.Module):
    """AdaBins decoder block: upsample to the skip's size, concatenate, two 3x3 conv-BN-LeakyReLU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        layers = []
        for c_in in (in_channels, out_channels):
            layers += [nn.Conv2d(c_in, out_channels, 3, padding=1, bias=False),
                       nn.BatchNorm2d(out_channels), nn.LeakyReLU()]
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=True)
        return self.net(torch.cat([x, skip], dim=1))


class MirroredDecoder(nn.Module):
    """Mirror of the encoder's five stages: 1x1 bottleneck conv, four skip-connected up blocks
    (stride 32 -> 2), and a 3x3 conv to `out_channels` maps at half the input resolution."""

    def __init__(self, encoder_channels: list[int], features: int, out_channels: int):
        super().__init__()
        c0, c1, c2, c3, c4 = encoder_channels  # strides 2, 4, 8, 16, 32
        self.bottleneck = nn.Conv2d(c4, features, 1)
        self.up = nn.ModuleList([
            UpSampleBN(features + c3, features // 2),
            UpSampleBN(features // 2 + c2, features // 4),
            UpSampleBN(features // 4 + c1, features // 8),
            UpSampleBN(features // 8 + c0, features // 16),
        ])
        self.head = nn.Conv2d(features // 16, out_channels, 3, padding=1)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = self.bottleneck(feats[4])
        for block, skip in zip(self.up, reversed(feats[:4])):
            x = block(x, skip)
        return self.head(x)


class ViTRefiner(nn.Module):
    """AdaBins' mini-ViT without its bin head (paper Sec. III-C.2).

    Patch embedding (16x16 conv) + learnable position embeddings -> 4-layer transformer. Its
    outputs for N query tokens are the "output embeddings"; a 3x3 conv of the decoder features,
    dot-multiplied with them, gives N attention maps.

    AdaBins takes the first N patch tokens as the queries, which crashes when the image has
    fewer than N patches (a 128x128 input has 16). Here the N queries are learnable tokens
    appended to the sequence, so any grid works; the position embeddings are a learnable grid
    resized to the actual patch grid, so any input size works.
    """

    def __init__(self, in_channels: int, n_queries: int, embed_dim: int = 128, patch_px: int = 16,
                 layers: int = 4, heads: int = 4, ff_dim: int = 1024, pos_grid: tuple[int, int] = (17, 30)):
        super().__init__()
        self.patch_embed = nn.Conv2d(in_channels, embed_dim, patch_px, stride=patch_px)
        self.pos_embed = nn.Parameter(torch.randn(1, embed_dim, *pos_grid) * 0.02)
        self.queries = nn.Parameter(torch.randn(1, n_queries, embed_dim) * 0.02)
        layer = nn.TransformerEncoderLayer(embed_dim, heads, ff_dim, dropout=0.0, batch_first=True)
        self.transformer = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.conv3x3 = nn.Conv2d(in_channels, embed_dim, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        patches = self.patch_embed(x)  # B,E,h,w
        pos = F.interpolate(self.pos_embed, size=patches.shape[-2:], mode="bilinear", align_corners=False)
        tokens = (patches + pos).flatten(2).transpose(1, 2)  # B,h*w,E
        queries = self.queries.expand(x.shape[0], -1, -1)
        out = self.transformer(torch.cat([tokens, queries], dim=1))
        embeddings = out[:, -queries.shape[1]:]  # B,N,E
        features = self.conv3x3(x)  # B,E,H,W
        return torch.einsum("behw,bne->bnhw", features, embeddings)


class CLViT(nn.Module):
    """Encoder (timm, features_only) -> mirrored decoder (N maps at 1/2 res) -> ViT refiner -> 1x1 conv
    -> bilinear upsampling to the input size. Works for any input size >= 64 px per side."""

    def __init__(self, encoder: str, n_maps: int, decoder_features: int,
                 pretrained: str | bool | None = None, embed_dim: int = 128):
        super().__init__()
        self.encoder = timm_backbone(encoder, pretrained, features_only=True)
        channels = self.encoder.feature_info.channels()
        self.decoder = MirroredDecoder(channels, decoder_features, n_maps)
        self.refiner = ViTRefiner(n_maps, n_maps, embed_dim=embed_dim)
        self.head = nn.Conv2d(n_maps, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.refiner(self.decoder(self.encoder(x)))
        logits = self.head(maps)
        return F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)


@register_model
def clvit_light(pretrained=None, **kwargs) -> CLViT:
    """CL-ViT light: MobileNetV3-Large encoder, 48 maps at half resolution (paper: 12.67 M parameters)."""
    kwargs = {"n_maps": 48, "decoder_features": 784, **kwargs}
    return CLViT("mobilenetv3_large_100", pretrained=pretrained, **kwargs)


@register_model
def clvit_base(pretrained=None, **kwargs) -> CLViT:
    """CL-ViT base: EfficientNet-B5 encoder, 128 maps at half resolution (paper: 313.7 MB fp32, ~78 M)."""
    kwargs = {"n_maps": 128, "decoder_features": 2160, **kwargs}
    return CLViT("efficientnet_b5", pretrained=pretrained, **kwargs)
