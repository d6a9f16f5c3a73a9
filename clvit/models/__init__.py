"""Caveline segmentation models. `create_model('clvit-light')` and friends; see `list_models()`."""

import importlib

from ._registry import create_model, list_models, register_model

# Importing the model files registers their constructors.
from . import clvit  # noqa: F401,E402
from . import efficientnet_lite  # noqa: F401,E402

try:  # the paper's baselines live in their own module
    importlib.import_module(f"{__name__}.baselines")
except ModuleNotFoundError as e:  # pragma: no cover - only while baselines.py is absent
    if e.name != f"{__name__}.baselines":
        raise

__all__ = ["create_model", "list_models", "register_model"]
