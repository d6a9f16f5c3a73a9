"""CL-ViT (paper Sec. III-C): encoder-decoder backbone -> ViT refiner -> conv + upsample.

    >>> import torch
    >>> from clvit.models import create_model
    >>> model = create_model("clvit-light").eval()
    >>> model(torch.zeros(1, 3, 135, 240)).shape
    torch.Size([1, 1, 135, 240])

Two builds of the light model:

- `clvit-light-paper`: the architecture as the paper describes it (AdaBins decoder with 3x3
  convs up to half resolution, 48 maps at 480x270, 12.7 M parameters). Kept so that the
  quality comparison stays runnable; at 960x540 on a CPU it is slow (docs/speed.md).
- `clvit-light`: the same CL-ViT (MobileNetV3-Large encoder, skip-connected decoder to half
  resolution, the same ViT refiner, full-resolution mask), made fast where a profiler found the
  time: a decoder of 1x1 + depthwise 3x3 convs with few channels at high resolution, tokens
  from 2x-pooled maps, and the refiner's 3x3 conv, dot product and 1x1 head computed as the
  single conv they are together (see `FastViTRefiner.logits`). Channels-last in PyTorch.

The file reads top to bottom: decoder blocks, the refiner, the models, registered constructors.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from ._pretrained import Pretrained, feature_channels, timm_backbone
from ._registry import register_model
from .base import AnySizeModel
from .layers import ConvNormAct, SeparableConvNormAct, TransformerBlock


class UpSampleBN(nn.Module):
    """AdaBins decoder block: upsample to the skip's size, concatenate, two 3x3 conv-BN-LeakyReLU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.net = nn.Sequential(
            ConvNormAct(in_channels, out_channels, 3, act=nn.LeakyReLU),
            ConvNormAct(out_channels, out_channels, 3, act=nn.LeakyReLU),
        )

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
        self.up = nn.ModuleList(
            [
                UpSampleBN(features + c3, features // 2),
                UpSampleBN(features // 2 + c2, features // 4),
                UpSampleBN(features // 4 + c1, features // 8),
                UpSampleBN(features // 8 + c0, features // 16),
            ]
        )
        self.head = nn.Conv2d(features // 16, out_channels, 3, padding=1)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = self.bottleneck(feats[4])
        for block, skip in zip(self.up, reversed(feats[:4]), strict=True):
            x = block(x, skip)
        return self.head(x)


class LightUpBlock(nn.Module):
    """UpSampleBN made cheap: ReLU(1x1 conv of [upsampled x, skip]) -> separable 3x3 conv.

    The 1x1 conv of a concatenation is the sum of 1x1 convs of its parts, and a 1x1 conv (and a
    batch norm) commutes with bilinear upsampling, so x is mixed at its own (4x smaller)
    resolution before it is upsampled. Each part has its own batch norm, which folds into its
    conv for inference. ReLU, not LeakyReLU, after the sum: ONNX Runtime fuses conv + add + ReLU
    into one kernel in its blocked layout, while a LeakyReLU there costs two layout reorders and
    a pass over the tensor. The skip must be exactly twice x's size (FastCLViT pads its input to
    a multiple of 32 px): a fixed 2x upsampling is what ONNX Runtime runs in its blocked layout.
    `conv=False` drops the separable conv (the sum is the block's output).
    """

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int, conv: bool = True):
        super().__init__()
        self.top = ConvNormAct(in_channels, out_channels, 1, act=None)
        self.lateral = ConvNormAct(skip_channels, out_channels, 1, act=None)
        self.act = nn.ReLU()
        self.conv = SeparableConvNormAct(out_channels, out_channels) if conv else nn.Identity()

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(self.top(x), scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.conv(self.act(x + self.lateral(skip)))


class LightDecoder(nn.Module):
    """The mirrored decoder's shape (four skip-connected up blocks, stride 32 -> 2) with channels
    `features` at stride 16 halving at each step and `out_channels` maps at half resolution."""

    def __init__(self, encoder_channels: list[int], features: int, out_channels: int, half_res_conv: bool = True):
        super().__init__()
        c0, c1, c2, c3, c4 = encoder_channels  # strides 2, 4, 8, 16, 32
        widths = [features, features // 2, features // 4]
        self.up = nn.ModuleList(
            [
                LightUpBlock(c4, c3, widths[0]),
                LightUpBlock(widths[0], c2, widths[1]),
                LightUpBlock(widths[1], c1, widths[2]),
                LightUpBlock(widths[2], c0, out_channels, conv=half_res_conv),
            ]
        )

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = feats[4]
        for block, skip in zip(self.up, reversed(feats[:4]), strict=True):
            x = block(x, skip)
        return x


def pad_to_at_least(x: torch.Tensor, size_px: int) -> torch.Tensor:
    """Zero-pad maps (B,C,H,W) at the bottom and right to at least size_px on both sides, so a
    map smaller than one patch (a tiny input) still gives one token instead of an error."""
    pad_h, pad_w = max(0, size_px - x.shape[-2]), max(0, size_px - x.shape[-1])
    return F.pad(x, (0, pad_w, 0, pad_h)) if pad_h or pad_w else x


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

    def __init__(
        self,
        in_channels: int,
        n_queries: int,
        embed_dim: int = 128,
        patch_px: int = 16,
        layers: int = 4,
        heads: int = 4,
        ff_dim: int = 1024,
        pos_grid: tuple[int, int] = (17, 30),
    ):
        super().__init__()
        self.patch_embed = nn.Conv2d(in_channels, embed_dim, patch_px, stride=patch_px)
        self.pos_embed = nn.Parameter(torch.randn(1, embed_dim, *pos_grid) * 0.02)
        self.queries = nn.Parameter(torch.randn(1, n_queries, embed_dim) * 0.02)
        self.blocks = nn.ModuleList([TransformerBlock(embed_dim, heads, ff_dim) for _ in range(layers)])
        self.conv3x3 = nn.Conv2d(in_channels, embed_dim, 3, padding=1)

    def patches(self, x: torch.Tensor) -> torch.Tensor:
        """Patch embeddings (B,E,h,w) of feature maps x (B,C,H,W)."""
        return self.patch_embed(pad_to_at_least(x, self.patch_embed.kernel_size[0]))

    def sequence(self, x: torch.Tensor) -> torch.Tensor:
        """The transformer's input (B, h*w + N, E): patch tokens + positions, then the N queries."""
        patches = self.patches(x)  # B,E,h,w
        pos = F.interpolate(self.pos_embed, size=patches.shape[-2:], mode="bilinear", align_corners=False)
        tokens = (patches + pos).flatten(2).transpose(1, 2)  # B,h*w,E
        return torch.cat([tokens, self.queries.expand(x.shape[0], -1, -1)], dim=1)

    def embeddings(self, x: torch.Tensor) -> torch.Tensor:
        """The N output embeddings (B,N,E) of the transformer for feature maps x (B,C,H,W)."""
        sequence = self.sequence(x)
        for block in self.blocks:
            sequence = block(sequence)
        return sequence[:, -self.queries.shape[1] :]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """N attention maps (B,N,H,W): the 3x3 conv's features dotted with each embedding."""
        features = self.conv3x3(x)  # B,E,H,W
        return torch.einsum("behw,bne->bnhw", features, self.embeddings(x))


class FastViTRefiner(ViTRefiner):
    """The paper's refiner computed the way a CPU runtime runs fastest (same parameters).

    `token_pool` > 1 average-pools the maps by that factor before the patch embedding, so a
    token sees patch_px x token_pool px of the maps through a patch conv token_pool^2 times
    smaller: the tokens carry global context (what the per-image kernel of `logits` is made
    from), for which a coarse look at the maps suffices.
    """

    def __init__(self, in_channels: int, n_queries: int, token_pool: int = 1, **kwargs: Any):
        super().__init__(in_channels, n_queries, **kwargs)
        self.token_pool = token_pool

    def patches(self, x: torch.Tensor) -> torch.Tensor:
        if self.token_pool > 1:
            x = F.avg_pool2d(x, self.token_pool)
        return self.patch_embed(pad_to_at_least(x, self.patch_embed.kernel_size[0]))

    def embeddings(self, x: torch.Tensor) -> torch.Tensor:
        """ViTRefiner.embeddings without the work whose result is thrown away: only the N query
        outputs are kept, so the last layer runs its attention and feed-forward for the queries
        alone (keys and values still come from the whole sequence). Same function."""
        sequence = self.sequence(x)
        *blocks, last = self.blocks
        for block in blocks:
            sequence = block(sequence)
        return last(sequence[:, -self.queries.shape[1] :], context=sequence)

    def logits(self, x: torch.Tensor, head: nn.Conv2d) -> torch.Tensor:
        """head(self(x)) for a 1x1 conv `head` with one output, computed as one 3x3 conv.

        The 3x3 conv, the dot product with the embeddings and the head are all linear in the
        features, so together they are one 3x3 conv C -> 1 whose kernel depends on the image:
        kernel[c] = sum_e (sum_n head[n] emb[n, e]) conv3x3[e, c]. Per pixel that is 9 C
        multiply-adds instead of 9 C E + E N. Same function, same parameters, same gradients.
        The conv itself is a matrix product to 9 tap maps (one per kernel position) summed
        shifted: runtimes prepack constant conv weights only, and this kernel is not constant.
        """
        assert self.conv3x3.bias is not None and head.bias is not None
        batch, channels, height, width = x.shape
        mix = torch.einsum("bne,n->be", self.embeddings(x), head.weight.flatten())  # B,E
        kernel = torch.einsum("be,eckl->bklc", mix, self.conv3x3.weight).reshape(batch, 9, channels)
        bias = mix @ self.conv3x3.bias + head.bias  # B
        taps = torch.matmul(kernel, x.reshape(batch, channels, height * width)).reshape(batch, 9, height, width)
        taps = F.pad(taps, (1, 1, 1, 1))  # the 3x3 conv's zero padding
        # narrow, not taps[..., dy : dy + height]: traced, the sizes are tensors, and that `+`
        # would be one more add than NNCF counted when it placed its quantisers (clvit.train.qat)
        out = sum(taps[:, 3 * dy + dx].narrow(1, dy, height).narrow(2, dx, width) for dy in range(3) for dx in range(3))
        return (out + bias.view(batch, 1, 1)).unsqueeze(1)


class CLViT(nn.Module):
    """Encoder (timm, features_only) -> mirrored decoder (N maps at 1/2 res) -> ViT refiner -> 1x1 conv
    -> bilinear upsampling to the input size. Works for any input size >= 64 px per side."""

    def __init__(
        self, encoder: str, n_maps: int, decoder_features: int, pretrained: Pretrained = None, embed_dim: int = 128
    ):
        super().__init__()
        self.encoder = timm_backbone(encoder, pretrained, features_only=True)
        channels = feature_channels(self.encoder)
        self.decoder = MirroredDecoder(channels, decoder_features, n_maps)
        self.refiner = ViTRefiner(n_maps, n_maps, embed_dim=embed_dim)
        self.head = nn.Conv2d(n_maps, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.refiner(self.decoder(self.encoder(x)))
        logits = self.head(maps)
        return F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)


class FastCLViT(AnySizeModel):
    """CL-ViT made fast for CPUs: encoder (timm, features_only) -> LightDecoder (`n_maps` maps at
    1/2 res) -> ViT refiner with `n_queries` output embeddings -> 1x1 conv, computed together as
    one image-dependent 3x3 conv -> 2x bilinear upsampling. Inputs are padded with zeros to a
    multiple of the encoder's stride, so that every upsampling is exactly 2x."""

    output_stride = 32
    pad_mode = "zeros"

    def __init__(
        self,
        encoder: str,
        n_maps: int,
        decoder_features: int,
        n_queries: int = 48,
        pretrained: Pretrained = None,
        embed_dim: int = 128,
        patch_px: int = 16,
        token_pool: int = 1,
        half_res_conv: bool = True,
        channels_last: bool = True,
    ):
        super().__init__()
        self.encoder = timm_backbone(encoder, pretrained, features_only=True)
        channels = feature_channels(self.encoder)
        self.decoder = LightDecoder(channels, decoder_features, n_maps, half_res_conv=half_res_conv)
        self.refiner = FastViTRefiner(n_maps, n_queries, token_pool=token_pool, embed_dim=embed_dim, patch_px=patch_px)
        self.head = nn.Conv2d(n_queries, 1, 1)
        # oneDNN runs depthwise and 1x1 convs several times faster on NHWC tensors
        self.channels_last = channels_last

    def forward_padded(self, x: torch.Tensor) -> torch.Tensor:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        logits = self.refiner.logits(self.decoder(self.encoder(x)), self.head)
        return F.interpolate(logits, scale_factor=2.0, mode="bilinear", align_corners=False)


@register_model
def clvit_light(pretrained: Pretrained = None, **kwargs: Any) -> FastCLViT:
    """CL-ViT light, fast build: MobileNetV3-Large encoder, light decoder (256 channels at 1/16,
    halving to 64 at 1/4, separable 3x3 convs there; 32 maps at half resolution from 1x1 convs),
    the paper's ViT refiner with 48 output embeddings on 16 px patches of those maps pooled 2x
    (64 px of input per token, the paper's 32 px: a quarter of the tokens). 5.87 M parameters."""
    kwargs = {"n_maps": 32, "decoder_features": 256, "patch_px": 16, "token_pool": 2, "half_res_conv": False, **kwargs}
    return FastCLViT("mobilenetv3_large_100", pretrained=pretrained, **kwargs)


@register_model
def clvit_light_paper(pretrained: Pretrained = None, **kwargs: Any) -> CLViT:
    """CL-ViT light as in the paper: 48 maps at half resolution (paper: 12.67 M parameters)."""
    kwargs = {"n_maps": 48, "decoder_features": 784, **kwargs}
    return CLViT("mobilenetv3_large_100", pretrained=pretrained, **kwargs)


@register_model
def clvit_base(pretrained: Pretrained = None, **kwargs: Any) -> CLViT:
    """CL-ViT base: EfficientNet-B5 encoder, 128 maps at half resolution (paper: 313.7 MB fp32, ~78 M)."""
    kwargs = {"n_maps": 128, "decoder_features": 2160, **kwargs}
    return CLViT("efficientnet_b5", pretrained=pretrained, **kwargs)
