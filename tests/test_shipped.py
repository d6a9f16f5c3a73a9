"""The shipped checkpoint (clvit.shipped): stored in fp16, used when no --weights is given, and it
finds the caveline in rendered frames of every site preset."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import TINY_CLVIT

from clvit.checkpoint import ModelMeta, load_model, read_meta, read_safetensors, save_checkpoint
from clvit.cli import main
from clvit.errors import ClvitError
from clvit.shipped import SHIPPED_WEIGHTS, halve_checkpoint, weights_or_shipped


def test_halved_checkpoint_keeps_metadata_integers_and_predictions(tmp_path):
    from clvit.models import create_model

    torch.manual_seed(0)
    source = tmp_path / "full.safetensors"
    meta = ModelMeta(model="clvit-light", width=64, height=48, model_kwargs=TINY_CLVIT, threshold=0.4)
    save_checkpoint(source, create_model("clvit-light", **TINY_CLVIT), meta)
    halved = halve_checkpoint(source, tmp_path / "half.safetensors")
    full_tensors, _ = read_safetensors(source)
    half_tensors, _ = read_safetensors(halved)
    assert set(half_tensors) == set(full_tensors)
    for name, tensor in full_tensors.items():
        want = torch.float16 if tensor.is_floating_point() else tensor.dtype
        assert half_tensors[name].dtype == want, name
    assert any(not t.is_floating_point() for t in full_tensors.values())  # batch-norm step counts were there
    assert read_meta(halved) == read_meta(source)
    # fp16 storage rounds each weight by at most 2^-11 of itself: the logits move little.
    x = torch.rand(1, 3, 48, 64)
    with torch.no_grad():
        a = load_model(source)[0](x)
        b = load_model(halved)[0](x)
    assert b.dtype == torch.float32
    assert torch.allclose(a, b, atol=0.05 * float(a.abs().max()) + 1e-3)


def test_halving_refuses_a_file_that_is_not_a_checkpoint(tmp_path):
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"\x00" * 16)
    with pytest.raises(ClvitError, match="x.safetensors"):
        halve_checkpoint(bad, tmp_path / "out.safetensors")
    assert not (tmp_path / "out.safetensors").exists()


def test_weights_or_shipped(capsys, tmp_path):
    assert weights_or_shipped(tmp_path / "w.onnx") == tmp_path / "w.onnx"
    assert capsys.readouterr().err == ""
    assert weights_or_shipped(None) == SHIPPED_WEIGHTS
    assert "rendered" in capsys.readouterr().err


def test_shipped_checkpoint_is_small_and_fp16():
    assert SHIPPED_WEIGHTS.is_file() and SHIPPED_WEIGHTS.stat().st_size < 16 * 2**20
    tensors, _ = read_safetensors(SHIPPED_WEIGHTS)
    assert {t.dtype for t in tensors.values() if t.is_floating_point()} == {torch.float16}


@pytest.mark.parametrize("site", ["florida", "mexico", "spain"])
def test_shipped_checkpoint_finds_the_line_in_each_preset(site, tmp_path):
    """In frames of each site preset, rendered with a seed none of its training frames used, the
    dominant line of the prediction lies along the true one (angle within 5 deg) in most frames."""
    from clvit.data.synth import write_dataset
    from clvit.inference import Predictor
    from clvit.io import read_image, read_mask
    from clvit.lines import acute_angle_deg, detect_lines

    meta = read_meta(SHIPPED_WEIGHTS)
    write_dataset(tmp_path, [site], per_site=5, size=(meta.width, meta.height), seed=12345, progress=False)
    predictor = Predictor.from_weights(SHIPPED_WEIGHTS, threads=1)
    found = 0
    for i in range(5):
        name = f"{site}_{i:05d}"
        true = detect_lines(read_mask(tmp_path / site / "masks" / f"{name}.png")).dominant
        line = detect_lines(predictor.mask(read_image(tmp_path / site / "images" / f"{name}.jpg"))).dominant
        found += line is not None and true is not None and acute_angle_deg(line.angle_deg, true.angle_deg) <= 5.0
    assert found >= 4


def test_detect_without_weights_uses_the_shipped_checkpoint(tmp_path, capsys):
    from clvit.io import write_image

    image = np.full((180, 320, 3), 40, np.uint8)
    image[:, 150:156] = 230
    write_image(tmp_path / "frame.png", image)
    assert main(["detect", str(tmp_path / "frame.png"), "--out", str(tmp_path / "det"), "--threads", "1"]) == 0
    assert "shipped checkpoint" in capsys.readouterr().err
    assert (tmp_path / "det" / "lines.jsonl").is_file()


def test_export_without_weights_exports_the_shipped_checkpoint_at_the_size_asked(tmp_path, capsys):
    """The camera-rate path of the model card: the shipped model exported at 480x270 still finds
    a plain bright line (x = 150..155 of 320) where the frame has it."""
    import json

    from clvit.io import write_image

    out = tmp_path / "fast.onnx"
    assert main(["export", "--out", str(out), "--size", "480x270", "--json"]) == 0
    captured = capsys.readouterr()
    assert "shipped checkpoint" in captured.err
    exported = json.loads(captured.out)
    assert (exported["model"], exported["width"], exported["height"]) == ("clvit-light-lite0", 480, 270)
    image = np.full((180, 320, 3), 40, np.uint8)
    image[:, 150:156] = 230
    write_image(tmp_path / "frame.png", image)
    assert main(["detect", str(tmp_path / "frame.png"), "--weights", str(out), "--out", str(tmp_path / "d")]) == 0
    record = json.loads((tmp_path / "d" / "lines.jsonl").read_text().splitlines()[0])
    dominant = record["dominant"]
    assert dominant is not None and abs(dominant["angle_deg"] - 90) < 5
    assert 148 <= (dominant["x1"] + dominant["x2"]) / 2 <= 158
