"""Caveline segmentation models. `create_model('clvit-light')` and friends; see `list_models()`."""

from ._registry import create_model, list_models, register_model

# Importing the model files registers their constructors.
from . import baselines, clvit  # noqa: E402,F401  (emanet registers through baselines)

__all__ = ["create_model", "list_models", "register_model"]
