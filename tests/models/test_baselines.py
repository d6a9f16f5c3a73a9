"""The paper's baselines: sizes, any input size, trainability, local pretrained weights, EMAU."""

import cv2
import numpy as np
import pytest
import torch
import torch.nn as nn
from safetensors.torch import save_file

from clvit.errors import ClvitError
from clvit.models import create_model, list_models
from clvit.models.baselines import PadToStride
from clvit.models.emanet import EMAU
from clvit.train import caveline_loss

BASELINES = ["unet", "deeplabv3plus", "pan", "dpt", "emanet"]

# Paper figures where it gives them (MB / 4 bytes); otherwise the documented library variant.
EXPECTED_PARAMS_M = {
    "unet": 31.0,  # paper 124.2 MB
    "deeplabv3plus": 26.0,  # paper 105 MB
    "dpt": 124.0,  # paper 496.2 MB; ours 134.2 M (smp's DPT decoder), see docs/models.md
    "pan": 24.26,  # smp PAN, ResNet-50 (paper gives no size)
    "emanet": 53.64,  # ResNet-101 + EMA head with 512 channels, 64 bases (paper gives no size)
}


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    return {name: create_model(name) for name in BASELINES}


def test_all_baselines_are_registered():
    assert set(BASELINES) <= set(list_models())


@pytest.mark.parametrize("name", BASELINES)
def test_parameter_count_within_15_percent(models, name):
    params_m = sum(p.numel() for p in models[name].parameters()) / 1e6
    assert abs(params_m - EXPECTED_PARAMS_M[name]) / EXPECTED_PARAMS_M[name] < 0.15, params_m


@pytest.mark.parametrize("name", BASELINES)
@pytest.mark.parametrize("hw", [(64, 64), (67, 131)])
def test_output_size_equals_input_size(models, name, hw):
    model = models[name].eval()
    with torch.inference_mode():
        out = model(torch.randn(2, 3, *hw))
    assert out.shape == (2, 1, *hw)
    assert torch.isfinite(out).all()


def test_full_resolution_odd_height():
    # 540 is not a multiple of 16: padded to 544 inside, cropped back.
    model = create_model("deeplabv3plus").eval()
    with torch.inference_mode():
        assert model(torch.randn(1, 3, 540, 960)).shape == (1, 1, 540, 960)


def line_batch(size_px: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """Two frames with a bright diagonal caveline on dark noise, and their masks."""
    rng = np.random.default_rng(0)
    images, masks = [], []
    for x0 in (8, 40):
        mask = np.zeros((size_px, size_px), np.uint8)
        cv2.line(mask, (x0, 0), (size_px - 1 - x0 // 2, size_px - 1), 1, 3)
        image = rng.normal(0.2, 0.1, (size_px, size_px, 3)) + 0.7 * mask[..., None]
        images.append(torch.from_numpy((image - 0.45) / 0.25).permute(2, 0, 1).float())
        masks.append(torch.from_numpy(mask)[None].float())
    return torch.stack(images), torch.stack(masks)


@pytest.mark.parametrize("name", BASELINES)
def test_a_few_training_steps_lower_the_loss(models, name):
    torch.manual_seed(0)
    model = models[name].train()
    images, masks = line_batch()
    lr = 1e-5 if name == "dpt" else 1e-4  # the ViT wants the smaller step, as usual
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(4):
        loss = caveline_loss(model(images), masks)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    model.eval()
    assert losses[-1] < losses[0], losses


def _encoder(model: nn.Module, name: str) -> nn.Module:
    if name == "unet":  # no separate backbone: the whole network
        return model.net
    if name == "dpt":  # the timm ViT inside smp's encoder wrapper
        return model.net.encoder.model
    return model.net.encoder


@pytest.mark.parametrize("name", ["unet", "deeplabv3plus", "dpt", "emanet"])
def test_pretrained_path_loads_the_encoder(models, tmp_path, name):
    donor = _encoder(models[name], name)
    # ImageNet-style file: a wrapper prefix and a classifier head the encoder lacks.
    state = {f"module.{k}": v.clone() for k, v in donor.state_dict().items()}
    state["fc.weight"] = torch.zeros(1000, 8)
    path = tmp_path / "weights.safetensors"
    save_file(state, path)
    torch.manual_seed(2)
    loaded = _encoder(create_model(name, pretrained=str(path)), name)
    for key, value in donor.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_pretrained_timm_resnet50_file_fits_deeplabv3plus_and_pan(tmp_path):
    import timm

    donor = timm.create_model("resnet50")  # a classifier checkpoint as timm writes it
    path = tmp_path / "resnet50.safetensors"
    save_file({k: v.contiguous() for k, v in donor.state_dict().items()}, path)
    for name in ("deeplabv3plus", "pan"):
        encoder = create_model(name, pretrained=str(path)).net.encoder
        assert torch.equal(encoder.conv1.weight, donor.conv1.weight)
        assert torch.equal(encoder.layer4[2].bn3.running_var, donor.layer4[2].bn3.running_var)


def test_pretrained_rejects_wrong_network_and_pickles(tmp_path):
    import timm

    path = tmp_path / "resnet50.safetensors"
    save_file(timm.create_model("resnet18").state_dict(), path)
    with pytest.raises(ClvitError, match="another network"):
        create_model("emanet", pretrained=str(path))  # resnet18 tensors do not fit ResNet-101
    (tmp_path / "weights.pth").write_bytes(b"\x80\x04 pickle")
    with pytest.raises(ClvitError, match="safetensors"):
        create_model("deeplabv3plus", pretrained=str(tmp_path / "weights.pth"))
    with pytest.raises(ClvitError, match="no hub weights"):
        create_model("unet", pretrained=True)


class _NeedsStride(nn.Module):
    """A pointwise 'network' that insists on sides divisible by 16, as many encoders do."""

    def forward(self, x):
        assert x.shape[-2] % 16 == 0 and x.shape[-1] % 16 == 0, x.shape
        return x[:, :1] * 2


@pytest.mark.parametrize("hw", [(67, 131), (64, 64), (20, 9)])
def test_pad_to_stride_crops_back_the_unpadded_result(hw):
    x = torch.randn(1, 3, *hw)
    out = PadToStride(_NeedsStride(), 16)(x)
    assert torch.equal(out, x[:, :1] * 2)  # padding never leaks into the visible pixels


def test_emau_bases_follow_a_moving_average_only_in_training():
    torch.manual_seed(0)
    emau = EMAU(channels=16, bases=4, iterations=3)
    x = torch.randn(2, 16, 8, 8)
    before = emau.mu.clone()
    emau.eval()
    with torch.no_grad():
        out = emau(x)
    assert out.shape == x.shape and torch.equal(emau.mu, before)
    emau.train()
    out = emau(x)
    assert not torch.equal(emau.mu, before)
    # bases stay unit vectors, and they moved by at most (1 - momentum) of the way
    assert torch.allclose(emau.mu.norm(dim=1), torch.ones(1, 4), atol=1e-5)
    assert (emau.mu - before).norm(dim=1).max() < 0.25
    # the final E-step keeps the gradient, so the input projection learns
    out.sum().backward()
    assert emau.conv_in.weight.grad is not None and emau.conv_in.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("name", ["deeplabv3plus", "pan"])  # the two with image-pooling branches
def test_trains_on_a_batch_of_one(models, name):
    # The training loop keeps a last batch of one frame; pooled BatchNorms must not fail on it.
    model = models[name].train()
    images, masks = line_batch()
    logits = model(images[:1])
    assert logits.shape == (1, 1, 64, 64)
    loss = caveline_loss(logits, masks[:1])
    # the loss by its definition (BCE of logits + soft Dice with smoothing 1), in float64 numpy
    x, y = logits.detach().double().numpy().ravel(), masks[:1].double().numpy().ravel()
    bce = np.mean(np.maximum(x, 0) - x * y + np.log1p(np.exp(-np.abs(x))))
    p = 1 / (1 + np.exp(-x))
    dice = 1 - (2 * (p * y).sum() + 1) / ((y * y).sum() + (p * p).sum() + 1)
    assert loss.item() == pytest.approx(bce + dice, rel=1e-4)
    loss.backward()
    grads = [param.grad for param in model.parameters() if param.requires_grad]
    # one frame reaches every weight, the image-pooling branch's included, and nothing blows up
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(bool(g.abs().sum() > 0) for g in grads) >= 0.9 * len(grads)
    model.zero_grad()
    model.eval()
