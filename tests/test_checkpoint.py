import pytest
import torch
from conftest import TINY_CLVIT
from safetensors.torch import save_file

from clvit.checkpoint import ModelMeta, load_model, read_meta, save_checkpoint
from clvit.errors import ClvitError
from clvit.models import create_model


def test_round_trip_keeps_weights_and_metadata(tmp_path):
    model = create_model("clvit-light", **TINY_CLVIT)
    meta = ModelMeta(model="clvit-light", width=320, height=180, threshold=0.4, model_kwargs=TINY_CLVIT)
    save_checkpoint(tmp_path / "w.safetensors", model, meta)
    loaded, got = load_model(tmp_path / "w.safetensors")
    assert got == meta
    assert not loaded.training
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), k
    assert not list(tmp_path.glob(".*.tmp")), "temporary file left behind"


def test_bad_checkpoints_give_one_line_errors(tmp_path):
    save_file({"x": torch.zeros(2)}, tmp_path / "plain.safetensors")
    with pytest.raises(ClvitError, match="not a clvit checkpoint"):
        read_meta(tmp_path / "plain.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"garbage that is not a header")
    with pytest.raises(ClvitError, match="not a readable"):
        load_model(tmp_path / "junk.safetensors")
    with pytest.raises(ClvitError, match="no such weights file"):
        load_model(tmp_path / "missing.safetensors")
    # weights of one architecture under another's name: "checkpoint of another model"
    odd = {"decoder_features": 64, "n_maps": 8}
    save_checkpoint(tmp_path / "lie.safetensors", create_model("clvit-light", **odd), ModelMeta(model="clvit-light"))
    with pytest.raises(ClvitError, match="do not fit model"):
        load_model(tmp_path / "lie.safetensors")
    save_checkpoint(
        tmp_path / "ok.safetensors",
        create_model("clvit-light", **odd),
        ModelMeta(model="clvit-light", model_kwargs=odd),
    )
    with pytest.raises(ClvitError, match="not 'clvit-base'"):
        load_model(tmp_path / "ok.safetensors", expect_model="clvit-base")
