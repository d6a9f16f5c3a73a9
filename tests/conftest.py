"""Shared fixtures: tiny rendered datasets and a tiny trained checkpoint, built once per session."""

from __future__ import annotations

import os

import pytest
import torch

# Two cores shared by the whole suite: one thread per test process keeps timings predictable.
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")

# A CL-ViT small enough to train in seconds, with the full architecture (encoder, decoder,
# ViT refiner); tests that check the real sizes build the registered defaults.
TINY_CLVIT = {"decoder_features": 128, "n_maps": 16}


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory):
    """ROOT/{florida,mexico,spain}/images|masks|lines.jsonl, 8 frames per site at 128x72."""
    from clvit.data.synth import write_dataset

    root = tmp_path_factory.mktemp("synthetic")
    write_dataset(root, ["florida", "mexico", "spain"], per_site=8, size=(128, 72), seed=0, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """An untrained tiny clvit-light saved as a checkpoint at 128x72 (pipeline tests need no skill)."""
    from clvit.checkpoint import ModelMeta, save_checkpoint
    from clvit.models import create_model

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "tiny.safetensors"
    model = create_model("clvit-light", **TINY_CLVIT)
    save_checkpoint(path, model, ModelMeta(model="clvit-light", width=128, height=72, model_kwargs=TINY_CLVIT))
    return path
