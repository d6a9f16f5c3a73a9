"""Backbone weights from a local file: the machines we build on have no model hub.

Only .safetensors is accepted: a pickled checkpoint can run code when loaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import torch.nn as nn

from ..errors import ClvitError

if TYPE_CHECKING:
    from timm.models import FeatureInfo

Pretrained = str | Path | bool | None
"""A local .safetensors file, True for the library's hub (where the machine has one), or None."""

_PREFIXES = ("module.", "model.", "encoder.", "backbone.")


def load_pretrained(module: nn.Module, path: str | Path, min_match: float = 0.9) -> None:
    """Load ImageNet (or any) weights for `module` from a .safetensors file.

    Keys may carry a wrapper prefix (module./model./encoder./backbone.) and may include heads
    the module lacks (a classifier); at least `min_match` of the module's tensors must be found
    with the right shapes, or the file is for another network and we say so.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if path.suffix != ".safetensors":
        raise ClvitError(f"{path}: pretrained weights must be a .safetensors file (pickled checkpoints are not loaded)")
    if not path.is_file():
        raise ClvitError(f"{path}: no such weights file")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise ClvitError(f"{path}: not a readable safetensors file ({e})") from None
    own = module.state_dict()
    matched = {}
    for key, tensor in state.items():
        for prefix in ("",) + _PREFIXES:
            name = key[len(prefix) :] if key.startswith(prefix) else None
            if name in own and own[name].shape == tensor.shape:
                matched[name] = tensor
                break
    wanted = [k for k in own if not k.endswith("num_batches_tracked")]
    share = sum(k in matched for k in wanted) / max(len(wanted), 1)
    if share < min_match:
        raise ClvitError(
            f"{path}: only {share:.0%} of the backbone's {len(wanted)} tensors found with matching "
            f"shapes; these weights are for another network"
        )
    module.load_state_dict(matched, strict=False)


def load_weights_file(module: nn.Module, pretrained: Pretrained) -> None:
    """Load `pretrained` into `module` where it names a file; True (the hub) is the library's job."""
    if isinstance(pretrained, (str, Path)):
        load_pretrained(module, pretrained)


def timm_backbone(name: str, pretrained: Pretrained, **kwargs: Any) -> nn.Module:
    """A timm model (often features_only=True) with weights from a local file, the hub, or none."""
    import timm

    model = timm.create_model(name, pretrained=pretrained is True, **kwargs)
    load_weights_file(model, pretrained)
    return model


def feature_channels(encoder: nn.Module) -> list[int]:
    """The channels of the maps a timm features_only model returns, shallow to deep."""
    return cast("FeatureInfo", encoder.feature_info).channels()
