import pytest
import torch

from clvit.errors import ClvitError
from clvit.models import create_model, list_models
from conftest import TINY_CLVIT


@pytest.mark.parametrize("name, expected_m", [("clvit-light", 12.67), ("clvit-base", 78.4)])
def test_parameter_counts_match_the_paper(name, expected_m):
    params = sum(p.numel() for p in create_model(name).parameters())
    assert abs(params / 1e6 - expected_m) / expected_m < 0.03


@pytest.mark.parametrize("hw", [(64, 64), (67, 131), (72, 128), (540, 960)])
def test_light_output_size_equals_input_size(hw):
    model = create_model("clvit-light").eval()
    with torch.inference_mode():
        out = model(torch.randn(1, 3, *hw))
    assert out.shape == (1, 1, *hw)
    assert torch.isfinite(out).all()


def test_base_on_an_odd_size():
    model = create_model("clvit-base").eval()
    with torch.inference_mode():
        assert model(torch.randn(1, 3, 67, 131)).shape == (1, 1, 67, 131)


def test_fewer_patch_tokens_than_output_embeddings():
    # 64x64 input -> 32x32 decoder maps -> a 2x2 patch grid: 4 tokens for 48 embeddings.
    model = create_model("clvit-light").eval()
    tokens = model.refiner.patch_embed(torch.zeros(1, 48, 32, 32)).flatten(2).shape[-1]
    assert tokens < model.refiner.queries.shape[1]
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
    assert {"clvit-light", "clvit-base"} <= set(list_models())
    with pytest.raises(ClvitError, match="unknown model"):
        create_model("no-such-model")
