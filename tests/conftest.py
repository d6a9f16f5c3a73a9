"""Shared fixtures: tiny rendered datasets and a tiny trained checkpoint, built once per session."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
import torch

# Two cores shared by the whole suite: one thread per test process keeps timings predictable.
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")
# The suite compiles throwaway OpenVINO models: none of them goes to the user's model cache.
os.environ.setdefault("CLVIT_OPENVINO_CACHE", "")

# A CL-ViT small enough to train in seconds, with the full architecture (encoder, decoder,
# ViT refiner); tests that check the real sizes build the registered defaults.
TINY_CLVIT = {"decoder_features": 128, "n_maps": 16}


class BrightPixels(torch.nn.Module):
    """A stand-in model: every bright pixel is caveline, so the lines found are the ones drawn."""

    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.tensor(8.0))

    def forward(self, x):
        return self.scale * (x.mean(dim=1, keepdim=True) - 0.5)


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


def make_site(root, site, n=2, size=(64, 48), mask_size=None):
    """ROOT/<site>/images|masks with n dark frames and a 2 px line in each mask (masks may differ in size)."""
    from clvit.io import write_image

    for i in range(n):
        image = np.full((size[1], size[0], 3), 40, np.uint8)
        mask = np.zeros((mask_size or size)[::-1], np.uint8)
        cv2.line(mask, (0, 5 + i), (mask.shape[1] - 1, 30), 255, 2)
        write_image(root / site / "images" / f"f{i}.png", image)
        write_image(root / site / "masks" / f"f{i}.png", mask)
