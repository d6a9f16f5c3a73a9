"""`--input-size` / `Predictor.from_weights(size=...)`: a checkpoint run at another input than the
one it was trained at. The reference is the same weights saved as if trained at that size, which
every runtime already runs at its own size; exported files refuse another size."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import TINY_CLVIT

from clvit.checkpoint import ModelMeta, load_model, save_checkpoint
from clvit.cli import main
from clvit.errors import ClvitError
from clvit.inference import Predictor
from clvit.io import write_image

SMALL = (64, 32)  # the tiny checkpoint was trained at 128x72


@pytest.fixture(scope="module")
def resaved(tiny_checkpoint, tmp_path_factory):
    """The tiny checkpoint's weights with metadata saying they were trained at SMALL."""
    model, _ = load_model(tiny_checkpoint)
    path = tmp_path_factory.mktemp("small") / "small.safetensors"
    save_checkpoint(
        path, model, ModelMeta(model="clvit-light", width=SMALL[0], height=SMALL[1], model_kwargs=TINY_CLVIT)
    )
    return path


def a_frame(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (90, 160, 3), dtype=np.uint8)


@pytest.mark.parametrize("runtime", ["torch", "onnx", pytest.param("openvino", marks=pytest.mark.slow)])
def test_a_checkpoint_runs_at_the_size_asked_for(tiny_checkpoint, resaved, runtime):
    if runtime == "openvino":
        pytest.importorskip("openvino")
    torch.manual_seed(0)
    asked = Predictor.from_weights(tiny_checkpoint, runtime=runtime, size=SMALL, precision="fp32")
    reference = Predictor.from_weights(resaved, runtime=runtime, precision="fp32")
    native = Predictor.from_weights(tiny_checkpoint, runtime=runtime, precision="fp32")
    frame = a_frame()
    assert (asked.meta.width, asked.meta.height) == SMALL
    assert asked.preprocess(frame).shape == (3, SMALL[1], SMALL[0])
    got = asked.probability(frame)
    assert got.shape == frame.shape[:2]
    np.testing.assert_allclose(got, reference.probability(frame), atol=1e-4)
    # and the size does something: at 128x72 the same weights give another map
    assert np.abs(native.probability(frame) - got).max() > 1e-3


def test_an_exported_model_refuses_another_size(tiny_checkpoint, tmp_path):
    onnx = tmp_path / "tiny.onnx"
    assert main(["export", "--weights", str(tiny_checkpoint), "--out", str(onnx)]) == 0
    assert Predictor.from_weights(onnx, size=(128, 72)).meta.width == 128  # its own size is fine
    with pytest.raises(ClvitError, match=r"tiny\.onnx: exported to run at 128x72, not 64x32"):
        Predictor.from_weights(onnx, size=SMALL)


def test_detect_says_the_size_it_ran_at(tiny_checkpoint, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    write_image(folder / "f0.png", a_frame(1))
    args = ["detect", str(folder), "--weights", str(tiny_checkpoint), "--no-frame-images", "--json"]
    assert main([*args, "--out", str(tmp_path / "a"), "--input-size", "64x32"]) == 0
    assert json.loads(capsys.readouterr().out)["model_input"] == "64x32"
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    assert json.loads(capsys.readouterr().out)["model_input"] == "128x72"


@pytest.mark.parametrize("bad", ["8x8", "64by32"])
def test_detect_refuses_a_bad_input_size_in_one_line(tiny_checkpoint, tmp_path, capsys, bad):
    args = ["detect", str(tmp_path), "--weights", str(tiny_checkpoint), "--out", str(tmp_path / "o")]
    assert main([*args, "--input-size", bad]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "--input-size" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()
