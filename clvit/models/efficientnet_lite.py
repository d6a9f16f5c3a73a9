"""CL-ViT light on an EfficientNet-Lite0 encoder: ReLU6 and no squeeze-excite, friendlier to int8
than MobileNetV3's hard-swish and SE. ImageNet weights: clvit.models.lite0_weights.

    >>> model = create_model("clvit-light-lite0")  # doctest: +SKIP
    >>> model = create_model("clvit-light-lite0", pretrained="weights/efficientnet_lite0.safetensors")  # doctest: +SKIP
"""

from __future__ import annotations

from ._registry import register_model
from .clvit import FastCLViT

TIMM_NAME = "efficientnet_lite0"


@register_model
def clvit_light_lite0(pretrained=None, **kwargs) -> FastCLViT:
    """CL-ViT light, fast build, on an EfficientNet-Lite0 encoder (ReLU6, no squeeze-excite); the
    decoder and refiner of clvit-light. `pretrained`: a .safetensors from convert_lite0_weights."""
    kwargs = {"n_maps": 32, "decoder_features": 256, "patch_px": 16, "token_pool": 2, "half_res_conv": False, **kwargs}
    return FastCLViT(TIMM_NAME, pretrained=pretrained, **kwargs)
