"""One model registry, in the manner of timm: constructors register themselves by decorator
next to their definition, and `create_model(name, **kw)` builds any of them."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch.nn as nn

from ..errors import ClvitError
from ._pretrained import Pretrained, imagenet_weights

_MODELS: dict[str, Callable[..., nn.Module]] = {}


def register_model(fn: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
    """Register `fn` under its name with '_' written as '-' (clvit_light -> 'clvit-light')."""
    name = fn.__name__.replace("_", "-")
    if name in _MODELS:
        raise RuntimeError(f"model {name!r} registered twice")
    _MODELS[name] = fn
    return fn


def list_models() -> list[str]:
    return sorted(_MODELS)


def create_model(name: str, *, pretrained: Pretrained = None, **kwargs: Any) -> nn.Module:
    """Build a registered model.

    Every model maps an RGB batch (B,3,H,W), normalised with ImageNet statistics, to caveline
    logits (B,1,H,W) of the same size. `pretrained` is a path to local backbone weights
    (.safetensors), "imagenet" (see `imagenet_weights`), True to use timm's hub (where the
    machine has one), or None.
    """
    if name not in _MODELS:
        raise ClvitError(f"unknown model {name!r}; choose one of: {', '.join(list_models())}")
    if pretrained == "imagenet":
        pretrained = imagenet_weights(name)
    if pretrained is not True:
        return _MODELS[name](pretrained=pretrained, **kwargs)
    try:
        return _MODELS[name](pretrained=True, **kwargs)
    except OSError as e:  # the hub's "not found / not cached" errors are OSErrors
        raise ClvitError(
            f"{name}: the hub's ImageNet weights could not be fetched ({str(e).splitlines()[0]})"
        ) from None
