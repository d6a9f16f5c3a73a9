"""ONNX export: checker, metadata, parity with PyTorch through ONNX Runtime, --runtime onnx."""

import json
import warnings

import numpy as np
import onnx
import pytest
import torch
import torch.nn.functional as F

from clvit.checkpoint import ModelMeta, load_model
from clvit.cli import main
from clvit.errors import ClvitError
from clvit.export import export_onnx, load_onnx, parity_max_abs_diff, read_onnx_meta
from clvit.inference import Predictor


@pytest.fixture(scope="module")
def exported(tiny_checkpoint, tmp_path_factory):
    """The tiny checkpoint exported once through the CLI at 96x64."""
    path = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    status = main(["export", "--weights", str(tiny_checkpoint), "--out", str(path), "--size", "96x64", "--json"])
    assert status == 0
    return path


def test_export_checks_and_carries_the_metadata(exported, tiny_checkpoint):
    proto = onnx.load(str(exported))
    onnx.checker.check_model(proto)
    assert [i.name for i in proto.graph.input] == ["image"]
    assert [o.name for o in proto.graph.output] == ["logits"]
    dims = [d.dim_value for d in proto.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 3, 64, 96]
    meta = read_onnx_meta(exported)
    _, original = load_model(tiny_checkpoint)
    assert (meta.model, meta.width, meta.height) == (original.model, 96, 64)  # the export size
    assert meta.threshold == original.threshold and meta.model_kwargs == original.model_kwargs
    assert meta.extra["onnx"] == {"opset": 17, "dynamic": False}


def test_onnx_runtime_matches_pytorch(exported, tiny_checkpoint):
    model, _ = load_model(tiny_checkpoint)
    runner = load_onnx(exported, threads=1)
    assert parity_max_abs_diff(model, runner, (96, 64), batch=2, seed=1) < 1e-3  # two single-frame runs

    frame = np.random.default_rng(0).integers(0, 256, (90, 150, 3), dtype=np.uint8)
    torch_predictor = Predictor.from_weights(tiny_checkpoint)
    torch_predictor.meta.width, torch_predictor.meta.height = 96, 64  # same input size as the export
    onnx_predictor = Predictor.from_weights(exported, runtime="onnx")
    assert onnx_predictor.runtime == "onnx"
    p_torch, p_onnx = torch_predictor.probability(frame), onnx_predictor.probability(frame)
    assert p_onnx.shape == (90, 150)
    assert np.abs(p_torch - p_onnx).max() < 1e-3


def test_export_cli_reports_parity(tiny_checkpoint, tmp_path, capsys):
    status = main(["export", "--weights", str(tiny_checkpoint), "--out", str(tmp_path / "m.onnx"), "--json"])
    assert status == 0
    report = json.loads(capsys.readouterr().out)
    assert report["max_abs_diff"] < 1e-3
    assert (report["width"], report["height"], report["dynamic"]) == (128, 72, False)  # the checkpoint's size
    assert report["size_mb"] > 0


def test_detect_with_onnx_weights_alone(exported, tmp_path, capsys):
    import cv2

    image = np.full((60, 100, 3), 30, np.uint8)
    cv2.imwrite(str(tmp_path / "f.png"), image)
    status = main(
        ["detect", str(tmp_path / "f.png"), "--weights", str(exported), "--out", str(tmp_path / "o"), "--json"]
    )
    assert status == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 1
    record = json.loads((tmp_path / "o" / "lines.jsonl").read_text())
    assert (record["width"], record["height"]) == (100, 60)


class TinyNet(torch.nn.Module):
    """A stand-in with the same contract (logits at the input's size) that exports in a second."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3, stride=2, padding=1)
        self.head = torch.nn.Conv2d(4, 1, 1)

    def forward(self, x):
        return F.interpolate(
            self.head(torch.relu(self.conv(x))), size=x.shape[-2:], mode="bilinear", align_corners=False
        )


def test_dynamic_export_runs_any_size(tmp_path):
    torch.manual_seed(0)
    model = TinyNet().eval()
    path = export_onnx(
        model, tmp_path / "dyn.onnx", size=(96, 64), dynamic=True, meta=ModelMeta(model="tiny", width=96, height=64)
    )
    runner = load_onnx(path)
    assert runner.fixed_batch == 1  # a batch runs frame by frame
    for batch, size in ((1, (96, 64)), (3, (150, 100)), (1, (70, 130))):
        assert parity_max_abs_diff(model, runner, size, batch=batch) < 1e-3
    assert read_onnx_meta(path).extra["onnx"]["dynamic"] is True


def test_a_failed_dynamic_export_is_one_plain_line_that_says_what_to_do(tmp_path, monkeypatch):
    """torch.onnx's own error (as torch 2.14 raises it for the CL-ViT builds with --dynamic): several
    lines with terminal colours. The error is its first line without them, and what to do."""

    def fails(*args, **kwargs):
        raise RuntimeError(
            "Failed to export the model with torch.export. \x1b[96mThis is step 1/3\x1b[0m.\nNext steps: ..."
        )

    monkeypatch.setattr(torch.onnx, "export", fails)
    with pytest.raises(ClvitError) as failed:
        export_onnx(TinyNet(), tmp_path / "d.onnx", size=(128, 72), dynamic=True, meta=ModelMeta(model="s"))
    assert str(failed.value) == (
        f"{tmp_path / 'd.onnx'}: ONNX export failed (RuntimeError: Failed to export the model with "
        "torch.export. This is step 1/3.); torch.export could not make every size of this model symbolic: "
        "export at a fixed size (--size WxH) instead"
    )
    assert not (tmp_path / "d.onnx").exists()


def test_bad_onnx_files(tmp_path, capsys):
    (tmp_path / "junk.onnx").write_bytes(b"definitely not protobuf")
    with pytest.raises(ClvitError, match="not a readable ONNX model"):
        load_onnx(tmp_path / "junk.onnx")
    with pytest.raises(ClvitError, match="no such ONNX file"):
        load_onnx(tmp_path / "missing.onnx")
    # a valid ONNX model that 'clvit export' did not write has no metadata
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(TinyNet().eval(), (torch.zeros(1, 3, 64, 64),), str(tmp_path / "plain.onnx"), dynamo=False)
    with pytest.raises(ClvitError, match="no 'clvit' metadata"):
        load_onnx(tmp_path / "plain.onnx")
    with pytest.raises(ClvitError, match="opset"):
        export_onnx(TinyNet(), tmp_path / "x.onnx", size=(64, 64), dynamic=True, opset=17)

    (tmp_path / "w.safetensors").write_bytes(b"nope")
    status = main(["export", "--weights", str(tmp_path / "w.safetensors"), "--out", str(tmp_path / "o.onnx")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and err[0].startswith("error: ") and "w.safetensors" in err[0]
    assert not (tmp_path / "o.onnx").exists()


def test_export_refuses_an_onnx_name_that_weights_would_not_recognise(tiny_checkpoint, tmp_path, capsys):
    for name, argv in (("m.txt", []), ("m.xml", ["--format", "onnx"])):
        status = main(["export", "--weights", str(tiny_checkpoint), "--out", str(tmp_path / name), *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert status == 2 and len(err) == 1 and "NAME.onnx" in err[0], err
        assert not (tmp_path / name).exists()
