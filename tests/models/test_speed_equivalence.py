"""Every speed rewrite that claims to compute the same function does, within float tolerance:
the fast refiner (collapsed 3x3 conv + dot product + head, last layer for the queries alone),
the light decoder's upsample-after-1x1 order, fused batch norm, channels-last, the squeeze-excite
gate for ONNX Runtime's blocked layout, ONNX Runtime."""

import copy

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from conftest import TINY_CLVIT

from clvit.models import create_model
from clvit.models.clvit import FastViTRefiner, ViTRefiner
from clvit.optimize import for_onnx_runtime, fuse_batchnorm, optimize_for_cpu

# The paper build with small widths: the same blocks, cheap enough for a test.
TINY_PAPER = {"decoder_features": 128, "n_maps": 16}


def with_batchnorm_statistics(model: nn.Module, size=(72, 128), channels=3) -> nn.Module:
    """Run a few training-mode batches so every batch norm has non-trivial running statistics
    (fresh ones are the identity, which would make a fusion test pass for the wrong reason)."""
    torch.manual_seed(0)
    model.train()
    with torch.no_grad():
        for _ in range(3):
            model(torch.randn(2, channels, *size) * 2 + 0.5)
    return model.eval()


def fast_refiner(patch_px=16, token_pool=1) -> FastViTRefiner:
    torch.manual_seed(0)
    refiner = FastViTRefiner(12, 10, token_pool=token_pool, embed_dim=32, patch_px=patch_px, ff_dim=64)
    with torch.no_grad():  # non-zero biases, so that the collapsed bias term is checked too
        refiner.conv3x3.bias.normal_()
        refiner.patch_embed.bias.normal_()
    return refiner.eval()


@pytest.mark.parametrize("hw", [(40, 56), (37, 71)])
def test_collapsed_refiner_equals_conv_dot_product_and_head(hw):
    refiner = fast_refiner()
    head = nn.Conv2d(10, 1, 1)
    x = torch.randn(3, 12, *hw)
    with torch.no_grad():
        explicit = head(ViTRefiner.forward(refiner, x))  # 3x3 conv -> N maps -> 1x1 conv
        collapsed = refiner.logits(x, head)
    assert collapsed.shape == (3, 1, *hw)
    torch.testing.assert_close(collapsed, explicit, rtol=1e-4, atol=1e-4)


def test_collapsed_refiner_has_the_same_gradients():
    x = torch.randn(2, 12, 32, 48)
    grads = []
    for collapsed in (False, True):
        refiner = fast_refiner().train()
        torch.manual_seed(1)
        head = nn.Conv2d(10, 1, 1)
        out = refiner.logits(x, head) if collapsed else head(ViTRefiner.forward(refiner, x))
        (out**2).mean().backward()
        grads.append({n: p.grad for n, p in [*refiner.named_parameters(), *head.named_parameters(prefix="head")]})
    assert grads[0].keys() == grads[1].keys()
    for name in grads[0]:
        torch.testing.assert_close(grads[1][name], grads[0][name], rtol=1e-3, atol=1e-5, msg=name)


@pytest.mark.parametrize("hw", [(64, 96), (70, 101)])
def test_last_layer_for_the_queries_alone_gives_the_same_embeddings(hw):
    refiner = fast_refiner(patch_px=8)
    x = torch.randn(2, 12, *hw)
    with torch.no_grad():
        fast, full = refiner.embeddings(x), ViTRefiner.embeddings(refiner, x)  # full: every token, every layer
    assert fast.shape == (2, 10, 32)
    torch.testing.assert_close(fast, full, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("hw", [(64, 96), (70, 101)])  # the second leaves a remainder the convs drop
def test_pooled_tokens_are_a_patch_conv_twice_as_large_with_weights_shared_over_2x2_blocks(hw):
    # what a token sees: 2x2 average pooling + 8 px patches = 16 px patches of the maps, weighted
    # by a kernel constant over each 2x2 block (a quarter of the parameters of a free 16 px kernel)
    refiner = fast_refiner(patch_px=8, token_pool=2)
    x = torch.randn(2, 12, *hw)
    big = refiner.patch_embed.weight.repeat_interleave(2, dim=2).repeat_interleave(2, dim=3) / 4
    with torch.no_grad():
        expected = F.conv2d(x, big, refiner.patch_embed.bias, stride=16)
        assert refiner.patches(x).shape == expected.shape == (2, 32, hw[0] // 16, hw[1] // 16)
        torch.testing.assert_close(refiner.patches(x), expected, rtol=1e-4, atol=1e-5)


def test_blocked_layout_squeeze_excite_computes_the_same_function():
    model = with_batchnorm_statistics(create_model("clvit-light", **TINY_CLVIT))
    rewritten = for_onnx_runtime(model)
    from timm.models._efficientnet_blocks import SqueezeExcite

    se = [m for m in rewritten.modules() if isinstance(m, SqueezeExcite)]
    assert len(se) == 8 and all(type(m) is not SqueezeExcite for m in se)  # every gate rewritten
    assert all(type(m) is SqueezeExcite for m in model.modules() if isinstance(m, SqueezeExcite))  # a copy
    x = torch.randn(2, 3, 67, 131)
    with torch.inference_mode():
        expected = model(x)
        torch.testing.assert_close(rewritten(x), expected, rtol=1e-5, atol=1e-5)
    assert rewritten.state_dict().keys() == model.state_dict().keys()


def test_one_by_one_conv_and_batchnorm_commute_with_2x_bilinear_upsampling():
    # why LightUpBlock mixes channels before upsampling: both orders give the same maps
    torch.manual_seed(0)
    top = with_batchnorm_statistics(nn.Sequential(nn.Conv2d(8, 5, 1), nn.BatchNorm2d(5)), size=(9, 13), channels=8)
    x = torch.randn(1, 8, 9, 13)
    up = lambda t: F.interpolate(t, scale_factor=2.0, mode="bilinear", align_corners=False)  # noqa: E731
    with torch.no_grad():
        torch.testing.assert_close(up(top(x)), top(up(x)), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name, kwargs", [("clvit-light", TINY_CLVIT), ("clvit-light-paper", TINY_PAPER)])
def test_fused_batchnorm_computes_the_same_function(name, kwargs):
    model = with_batchnorm_statistics(create_model(name, **kwargs))
    fused = fuse_batchnorm(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fused.modules())
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())  # the original is untouched
    x = torch.randn(2, 3, 67, 131)
    with torch.inference_mode():
        expected, got = model(x), fused(x)
    assert expected.abs().max() > 0.05  # a real signal, not all zeros
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)


def test_fuse_batchnorm_refuses_a_training_model():
    with pytest.raises(ValueError, match="eval"):
        fuse_batchnorm(create_model("clvit-light", **TINY_CLVIT).train())


def test_channels_last_and_optimize_for_cpu_compute_the_same_function():
    model = with_batchnorm_statistics(create_model("clvit-light", **TINY_CLVIT))
    contiguous = copy.deepcopy(model)
    contiguous.channels_last = False
    optimized = optimize_for_cpu(model)
    x = torch.randn(1, 3, 72, 128)
    with torch.inference_mode():
        expected = contiguous(x)
        torch.testing.assert_close(model(x), expected, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(optimized(x), expected, rtol=1e-4, atol=1e-4)
        assert model(x).is_contiguous()  # callers get a plain NCHW tensor back


@pytest.mark.parametrize("name, kwargs", [("clvit-light", {}), ("clvit-light-paper", TINY_PAPER)])
def test_onnx_runtime_matches_pytorch(tmp_path, name, kwargs):
    from clvit.export import export_onnx, load_onnx

    model = with_batchnorm_statistics(create_model(name, **kwargs))
    path = export_onnx(model, tmp_path / "m.onnx", size=(131, 67))
    x = torch.randn(1, 3, 67, 131)
    with torch.inference_mode():
        expected = model(x).numpy()
    got = load_onnx(path, threads=1).run(x.numpy())
    assert got.shape == expected.shape == (1, 1, 67, 131)
    assert np.abs(expected).max() > 0.05
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-3)
