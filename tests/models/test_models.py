import param_counts
import pytest
import torch
from conftest import TINY_CLVIT

from clvit.errors import ClvitError
from clvit.models import create_model, list_models
from clvit.models.base import AnySizeModel


@pytest.mark.parametrize("name, expected_m", [("clvit-light-paper", 12.67), ("clvit-base", 78.4)])
def test_parameter_counts_match_the_paper(name, expected_m):
    params = sum(p.numel() for p in create_model(name).parameters())
    assert abs(params / 1e6 - expected_m) / expected_m < 0.03


def test_fast_light_parameter_count():
    # docs/speed.md: encoder 2.97 M + light decoder 0.42 M + refiner 2.48 M (1.05 M of it
    # the 16x16 patch embedding of 32 pooled maps) + head; the paper build has 12.77 M.
    # Expected counts are derived from the layer shapes (tests/param_counts.py; the encoder on
    # torchvision's own MobileNetV3-Large): 5_866_913 = 2_971_952 + 418_368 + 2_476_593.
    model = create_model("clvit-light")
    params = sum(p.numel() for p in model.parameters())
    assert params == param_counts.clvit_light_params() == 5_866_913
    assert sum(p.numel() for p in model.decoder.parameters()) == param_counts.clvit_light_decoder()
    assert model.refiner.patch_embed.weight.shape == (128, 32, 16, 16)
    assert sum(p.numel() for p in model.encoder.parameters()) == param_counts.torchvision_features(
        "mobilenet_v3_large"
    )  # MobileNetV3-Large, as in the paper
    assert (
        sum(p.numel() for p in model.refiner.parameters()) + sum(p.numel() for p in model.head.parameters())
        == param_counts.clvit_light_refiner_and_head()
    )


@pytest.mark.parametrize("name", ["clvit-light", "clvit-light-paper"])
@pytest.mark.parametrize("hw", [(64, 64), (67, 131), (72, 128)])
def test_light_output_size_equals_input_size(name, hw):
    model = create_model(name).eval()
    with torch.inference_mode():
        out = model(torch.randn(1, 3, *hw))
    assert out.shape == (1, 1, *hw)
    assert torch.isfinite(out).all()


def test_fast_light_at_the_paper_size():
    model = create_model("clvit-light").eval()
    with torch.inference_mode():
        out = model(torch.randn(1, 3, 540, 960))
    assert out.shape == (1, 1, 540, 960) and torch.isfinite(out).all()


def test_base_on_an_odd_size():
    model = create_model("clvit-base").eval()
    with torch.inference_mode():
        assert model(torch.randn(1, 3, 67, 131)).shape == (1, 1, 67, 131)


@pytest.mark.parametrize("name, maps, tokens", [("clvit-light-paper", 48, 4), ("clvit-light", 32, 1)])
def test_fewer_patch_tokens_than_output_embeddings(name, maps, tokens):
    # 64x64 input -> 32x32 decoder maps -> a 2x2 grid of 16 px patches (paper) or, pooled to
    # 16x16, one 16 px patch (fast build): fewer tokens than the 48 output embeddings.
    model = create_model(name).eval()
    assert model.refiner.patches(torch.zeros(1, maps, 32, 32)).flatten(2).shape[-1] == tokens
    assert tokens < model.refiner.queries.shape[1] == 48
    with torch.inference_mode():
        assert model(torch.randn(2, 3, 64, 64)).shape == (2, 1, 64, 64)


def test_pretrained_backbone_from_local_safetensors(tmp_path):
    from safetensors.torch import save_file

    donor = create_model("clvit-light", **TINY_CLVIT)
    # An ImageNet-style file: wrapper prefix, plus a classifier the features-only encoder lacks.
    state = {f"module.{k}": v.clone() for k, v in donor.encoder.state_dict().items()}
    state["classifier.weight"] = torch.zeros(1000, 1280)
    save_file(state, tmp_path / "mnv3.safetensors")
    model = create_model("clvit-light", pretrained=str(tmp_path / "mnv3.safetensors"), **TINY_CLVIT)
    for k, v in donor.encoder.state_dict().items():
        assert torch.equal(model.encoder.state_dict()[k], v), k
    save_file({"x": torch.zeros(3)}, tmp_path / "other.safetensors")
    with pytest.raises(ClvitError, match="another network"):
        create_model("clvit-light", pretrained=str(tmp_path / "other.safetensors"))
    (tmp_path / "pickled.pth").write_bytes(b"\x80\x04 not a safetensors file")
    with pytest.raises(ClvitError, match="safetensors"):
        create_model("clvit-light", pretrained=str(tmp_path / "pickled.pth"))


def test_registry():
    assert {"clvit-light", "clvit-light-paper", "clvit-base"} <= set(list_models())
    with pytest.raises(ClvitError, match="unknown model"):
        create_model("no-such-model")


def test_transformer_block_is_pytorchs_post_norm_encoder_layer():
    # the reference: nn.TransformerEncoderLayer as AdaBins (and so the paper's refiner) uses it
    from clvit.models.layers import TransformerBlock

    torch.manual_seed(0)
    reference = torch.nn.TransformerEncoderLayer(32, 4, 64, dropout=0.0, batch_first=True).eval()
    block = TransformerBlock(dim=32, heads=4, mlp_dim=64).eval()
    attn = reference.self_attn
    with torch.no_grad():
        for p in reference.parameters():  # non-trivial norms and biases
            p.add_(torch.randn_like(p) * 0.1)
        block.attn.query.weight.copy_(attn.in_proj_weight[:32])  # PyTorch packs q, k, v in that order
        block.attn.query.bias.copy_(attn.in_proj_bias[:32])
        block.attn.key_value.weight.copy_(attn.in_proj_weight[32:])
        block.attn.key_value.bias.copy_(attn.in_proj_bias[32:])
        block.attn.proj.load_state_dict(attn.out_proj.state_dict())
        block.mlp[0].load_state_dict(reference.linear1.state_dict())
        block.mlp[2].load_state_dict(reference.linear2.state_dict())
        block.norm1.load_state_dict(reference.norm1.state_dict())
        block.norm2.load_state_dict(reference.norm2.state_dict())
    x = torch.randn(2, 9, 32)
    with torch.no_grad():
        expected = reference(x)
        torch.testing.assert_close(block(x), expected, rtol=1e-5, atol=1e-5)
        # the last 3 tokens alone, attending to the whole sequence: the same rows
        torch.testing.assert_close(block(x[:, -3:], context=x), expected[:, -3:], rtol=1e-5, atol=1e-5)


class _RecordsItsInput(AnySizeModel):
    output_stride = 16

    def forward_padded(self, x):
        self.seen = x
        return x[:, :1] * 2


@pytest.mark.parametrize("pad_mode", ["zeros", "reflect"])
@pytest.mark.parametrize("hw", [(67, 131), (64, 64), (20, 9)])
def test_any_size_model_pads_bottom_right_to_the_stride_and_crops_back(pad_mode, hw):
    model = _RecordsItsInput()
    model.pad_mode = pad_mode
    x = torch.randn(1, 3, *hw)
    out = model(x)
    height, width = hw
    padded_hw = (-(-height // 16) * 16, -(-width // 16) * 16)
    assert model.seen.shape[-2:] == padded_hw
    assert torch.equal(model.seen[..., :height, :width], x)  # the image sits top-left
    assert torch.equal(out, x[:, :1] * 2) and out.is_contiguous()
    pad_bottom, pad_right = padded_hw[0] - height, padded_hw[1] - width
    if pad_mode == "zeros":
        assert model.seen[..., height:, :].abs().sum() == 0 and model.seen[..., width:].abs().sum() == 0
    elif 0 < pad_bottom < height and pad_right < width:  # a mirror about the last row
        assert torch.equal(model.seen[..., height, :width], x[..., height - 2, :])
    elif pad_bottom >= height:  # pads larger than the image replicate the edge
        assert torch.equal(model.seen[..., -1, :width], x[..., -1, :])


def test_fast_light_pads_with_zeros_to_its_encoders_stride():
    model = create_model("clvit-light", **TINY_CLVIT)
    assert (model.output_stride, model.pad_mode) == (32, "zeros")
    assert isinstance(model, AnySizeModel) and isinstance(create_model("unet"), AnySizeModel)


@pytest.mark.parametrize("name", ["clvit-light", "clvit-light-paper"])
@pytest.mark.parametrize("height,width", [(16, 16), (32, 32), (24, 40), (48, 64)])
def test_clvit_runs_on_inputs_smaller_than_one_refiner_patch(name, height, width):
    """Below ~64 px the refiner's (pooled) maps are smaller than its 16 px patch: they are padded
    to one patch instead of failing with 'kernel size can't be greater than input size'."""
    model = create_model(name, **({"decoder_features": 64, "n_maps": 8} if name == "clvit-light" else {})).eval()
    with torch.inference_mode():
        out = model(torch.randn(1, 3, height, width))
    assert out.shape == (1, 1, height, width) and torch.isfinite(out).all()
