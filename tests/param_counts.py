"""Parameter counts and FLOPs derived by hand from the architectures' layer shapes.

Encoders are counted on torchvision's independent builds of the same networks (ResNet-50 and
MobileNetV3-Large, classifier dropped); everything clvit or smp adds on top is counted here
layer by layer, so a test comparing against these numbers does not compare the code with itself.
"""

from __future__ import annotations


def conv(c_in: int, c_out: int, k: int = 1, groups: int = 1, bias: bool = False) -> int:
    return c_out * (c_in // groups) * k * k + (c_out if bias else 0)


def bn(c: int) -> int:
    return 2 * c  # weight and bias (running statistics are buffers)


def linear(n_in: int, n_out: int) -> int:
    return n_in * n_out + n_out


def separable(c_in: int, c_out: int) -> int:
    """3x3 depthwise + 1x1 pointwise, no biases."""
    return conv(c_in, c_in, 3, groups=c_in) + conv(c_in, c_out)


def transformer_layer(d: int, ff: int) -> int:
    """nn.TransformerEncoderLayer: q/k/v and output projections, two-layer MLP, two LayerNorms."""
    return linear(d, 3 * d) + linear(d, d) + linear(d, ff) + linear(ff, d) + 2 * 2 * d


def torchvision_features(name: str) -> int:
    import torchvision

    net = getattr(torchvision.models, name)(weights=None)
    if name.startswith("resnet"):
        return sum(p.numel() for n, p in net.named_parameters() if not n.startswith("fc."))
    return sum(p.numel() for p in net.features.parameters())


def deeplabv3plus_decoder(encoder_out: int = 2048, skip: int = 256, c: int = 256) -> int:
    aspp = (
        conv(encoder_out, c)
        + bn(c)  # 1x1 branch
        + 3 * (separable(encoder_out, c) + bn(c))  # dilations 12, 24, 36
        + conv(encoder_out, c)
        + bn(c)  # image pooling
        + conv(5 * c, c)
        + bn(c)
    )  # projection of the five branches
    after_aspp = separable(c, c) + bn(c)
    skip_block = conv(skip, 48) + bn(48)
    fuse = separable(c + 48, c) + bn(c)
    return aspp + after_aspp + skip_block + fuse


def deeplabv3plus_params() -> int:
    """smp DeepLabV3+ over ResNet-50, one class: encoder + decoder + 1x1 head with bias."""
    return torchvision_features("resnet50") + deeplabv3plus_decoder() + conv(256, 1, bias=True)


def clvit_light_decoder() -> int:
    """Four up blocks over MobileNetV3-Large's 960/112/40/24/16 channels to 256/128/64/32:
    a 1x1 conv-BN of the coarser input (top) and of the skip (lateral); the first three then a
    separable conv with a BN after each half."""
    total = 0
    for c_top, c_skip, c in ((960, 112, 256), (256, 40, 128), (128, 24, 64), (64, 16, 32)):
        total += conv(c_top, c) + bn(c) + conv(c_skip, c) + bn(c)
        if c != 32:
            total += conv(c, c, 3, groups=c) + bn(c) + conv(c, c) + bn(c)
    return total


def clvit_light_refiner_and_head(d: int = 128, maps: int = 32, queries: int = 48, layers: int = 4) -> int:
    pos_embed = d * 17 * 30  # one embedding per 16x16 patch of the 1/2-resolution maps (2x pooled) at 960x540
    return (
        pos_embed
        + queries * d
        + conv(maps, d, 16, bias=True)
        + layers * transformer_layer(d, 1024)
        + conv(maps, d, 3, bias=True)
        + conv(queries, 1, bias=True)
    )


def clvit_light_params() -> int:
    return torchvision_features("mobilenet_v3_large") + clvit_light_decoder() + clvit_light_refiner_and_head()


def unet_gflops(h: int, w: int) -> float:
    """FLOPs (2 x multiply-adds) of the original U-Net (64..1024 channels) at h x w."""
    widths = (64, 128, 256, 512, 1024)
    macs, c_in = 0, 3
    for level, c in enumerate(widths):  # double 3x3 convs at h/2^level
        pixels = (h >> level) * (w >> level)
        macs += 9 * pixels * (c_in * c + c * c)
        c_in = c
    for level, c in zip((3, 2, 1, 0), widths[:0:-1]):  # 2x2 transposed conv up to h/2^level, then double conv
        pixels = (h >> level) * (w >> level)
        macs += c * (c // 2) * pixels  # each output pixel gets one tap of the 2x2 kernel per in/out pair
        macs += 9 * pixels * (c * (c // 2) + (c // 2) * (c // 2))
    macs += 64 * h * w  # 1x1 head
    return 2 * macs / 1e9
