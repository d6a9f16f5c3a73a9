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

SMALL = (96, 64)  # the tiny checkpoint was trained at 128x72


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
    with pytest.raises(ClvitError, match=r"tiny\.onnx: exported to run at 128x72, not 96x64"):
        Predictor.from_weights(onnx, size=SMALL)


@pytest.mark.parametrize("runtime", ["onnx", "openvino"])
def test_a_fixed_size_export_is_refused_before_it_is_compiled(tiny_checkpoint, tmp_path, monkeypatch, runtime):
    if runtime == "openvino":
        pytest.importorskip("openvino")
    onnx = tmp_path / "tiny.onnx"
    assert main(["export", "--weights", str(tiny_checkpoint), "--out", str(onnx)]) == 0

    def compiled(*args, **kwargs):
        raise AssertionError("compiled before the size was checked")

    monkeypatch.setattr("clvit.export.load_onnx", compiled)
    monkeypatch.setattr("clvit.openvino_ir.compile_ir", compiled)
    with pytest.raises(ClvitError, match="exported to run at 128x72"):
        Predictor.from_weights(onnx, runtime=runtime, size=SMALL)


def test_detect_says_the_size_it_ran_at(tiny_checkpoint, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    write_image(folder / "f0.png", a_frame(1))
    args = ["detect", str(folder), "--weights", str(tiny_checkpoint), "--no-frame-images", "--json"]
    assert main([*args, "--out", str(tmp_path / "a"), "--input-size", "96x64"]) == 0
    assert json.loads(capsys.readouterr().out)["model_input"] == "96x64"
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    assert json.loads(capsys.readouterr().out)["model_input"] == "128x72"


@pytest.mark.parametrize(
    "bad,says",
    [
        ("8x8", "--input-size"),
        ("64by32", "--input-size"),
        ("63x64", "input size 63x64: each side must be 64 to 1920 px"),
        ("8192x8192", "input size 8192x8192: each side must be 64 to 1920 px"),  # was out of memory, a traceback
    ],
)
def test_detect_refuses_a_bad_input_size_in_one_line(tiny_checkpoint, tmp_path, capsys, bad, says):
    args = ["detect", str(tmp_path), "--weights", str(tiny_checkpoint), "--out", str(tmp_path / "o")]
    assert main([*args, "--input-size", bad]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and says in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("runtime", ["onnx", "openvino"])
def test_a_dynamic_export_runs_at_the_size_asked_for(tmp_path, runtime):
    """`clvit export --dynamic` runs at any size (64..1920 a side), so it takes --input-size like a
    checkpoint; the reference is the same model exported at that fixed size."""
    if runtime == "openvino":
        pytest.importorskip("openvino")
    from conftest import BrightPixels

    from clvit.export import export_onnx

    meta = ModelMeta(model="bright", width=96, height=64)
    dynamic = export_onnx(BrightPixels(), tmp_path / "dyn.onnx", size=(96, 64), dynamic=True, meta=meta)
    fixed = export_onnx(BrightPixels(), tmp_path / "fixed.onnx", size=(160, 96), meta=meta)
    asked = Predictor.from_weights(dynamic, runtime=runtime, size=(160, 96), precision="fp32")
    frame = a_frame(2)
    assert asked.preprocess(frame).shape == (3, 96, 160)
    reference = Predictor.from_weights(fixed, runtime=runtime, precision="fp32").probability(frame)
    np.testing.assert_allclose(asked.probability(frame), reference, atol=1e-4)
