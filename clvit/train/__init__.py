"""Training: one loop for every registered model, in one process or many (torchrun).

    from clvit.train import TrainConfig, train
    result = train(TrainConfig(data="data", out="runs/light"))   # result.best, result.last

    config.py    TrainConfig (help text and bounds as field metadata), RECIPES, YAML files, the run record
    trainer.py   Trainer (setup, step, end of epoch, save state, run) and train()
    state.py     the resume state (LoopPosition, state.safetensors)
    loss.py      caveline_loss;  sampler.py  EpochSampler;  schedule.py  optimiser + learning rate
    qat.py       quantisation-aware fine-tuning for int8 IRs (`clvit export --int8 --qat`)

The configuration needs no torch, so the command line can build its flags from it at once; the
loop's names are imported on first use.
"""

from __future__ import annotations

import importlib

from .config import RECIPES, TrainConfig

_LAZY = {
    "train": "trainer",
    "Trainer": "trainer",
    "TrainResult": "trainer",
    "amp_dtype": "trainer",
    "caveline_loss": "loss",
    "EpochSampler": "sampler",
    "LoopPosition": "state",
}

__all__ = ["RECIPES", "TrainConfig", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
