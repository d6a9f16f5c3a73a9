"""Caveline segmentation models. `create_model('clvit-light')` and friends; see `list_models()`."""

# Importing the model files registers their constructors.
from . import baselines, clvit, efficientnet_lite  # noqa: F401
from ._registry import create_model, list_models, register_model

__all__ = ["create_model", "list_models", "register_model"]
