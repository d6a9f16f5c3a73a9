"""OpenVINO runtime: the same mask as PyTorch fp32 in each precision, the IR's metadata, int8
through NNCF with its accuracy check, and the bf16 fallback on CPUs without it."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("openvino")

from clvit.checkpoint import load_model  # noqa: E402
from clvit.cli import main  # noqa: E402
from clvit.errors import ClvitError  # noqa: E402
from clvit.inference import Predictor  # noqa: E402
from clvit.openvino_ir import load_openvino, read_ir_meta, resolve_precision  # noqa: E402


@pytest.fixture(scope="module")
def ir(tiny_checkpoint, tmp_path_factory):
    path = tmp_path_factory.mktemp("ir") / "tiny.xml"
    assert main(["export", "--weights", str(tiny_checkpoint), "--out", str(path), "--json"]) == 0
    return path


def frame_of(size=(128, 72), seed=3):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 60, (size[1], size[0], 3), dtype=np.uint8)
    image[30:36, :, :] = 230  # a bright horizontal band: something for the model to respond to
    return image


def test_ir_carries_the_metadata_and_loads_as_weights(ir, tiny_checkpoint):
    meta = read_ir_meta(ir)
    _, original = load_model(tiny_checkpoint)
    assert (meta.model, meta.width, meta.height, meta.threshold) == (original.model, 128, 72, original.threshold)
    assert meta.model_kwargs == original.model_kwargs and meta.extra["openvino"] == {"precision": "fp32"}
    assert ir.with_suffix(".bin").is_file()
    assert Predictor.from_weights(ir).runtime == "openvino"  # by suffix


@pytest.mark.parametrize("precision,max_prob_diff", [("fp32", 1e-4), ("bf16", 0.05)])
def test_openvino_matches_pytorch_fp32(ir, tiny_checkpoint, precision, max_prob_diff):
    """fp32 agrees to float rounding; bf16 (8-bit mantissa) within a tolerance measured on this
    tiny model (largest probability difference ~0.01 over random and banded frames)."""
    reference = Predictor.from_weights(tiny_checkpoint, runtime="torch")
    runner = Predictor.from_weights(ir, runtime="openvino", precision=precision)
    if precision == "bf16" and runner.precision != "bf16":
        pytest.skip("this CPU has no bf16")
    for seed in range(3):
        frame = frame_of(seed=seed)
        diff = np.abs(runner.probability(frame) - reference.probability(frame)).max()
        assert diff < max_prob_diff, (precision, seed, diff)


def test_a_checkpoint_runs_in_openvino_directly(tiny_checkpoint):
    reference = Predictor.from_weights(tiny_checkpoint)
    runner = Predictor.from_weights(tiny_checkpoint, runtime="openvino", precision="fp32")
    frame = frame_of(seed=5)
    assert np.abs(runner.probability(frame) - reference.probability(frame)).max() < 1e-4


def test_bf16_falls_back_with_a_message_where_the_cpu_has_none():
    said = []
    assert resolve_precision("bf16", False, {"bf16": False}, warn=said.append) == "fp32"
    assert said and "no bf16" in said[0]
    assert resolve_precision("auto", False, {"bf16": False}) == "fp32"
    assert resolve_precision("auto", False, {"bf16": True}) == "bf16"
    assert resolve_precision("auto", True, {"bf16": True}) == "int8"
    with pytest.raises(ClvitError, match="quantised"):
        resolve_precision("int8", False, {"bf16": True})
    with pytest.raises(ClvitError, match="precision 'fp16'"):
        resolve_precision("fp16", False, {})


def test_int8_export_is_checked_against_fp32(tiny_checkpoint, synthetic_root, tmp_path, capsys):
    out = tmp_path / "q.xml"
    # an untrained model: IoU near 0 in both precisions, so the drop is small and it is kept
    status = main(
        [
            "export",
            "--weights",
            str(tiny_checkpoint),
            "--out",
            str(out),
            "--int8",
            "--calibrate",
            str(synthetic_root / "florida" / "images"),
            "--calibration-frames",
            "4",
            "--check-data",
            str(synthetic_root),
            "--check-sites",
            "mexico",
            "--json",
        ]
    )
    assert status == 0
    result = json.loads(capsys.readouterr().out)
    assert result["precision"] == "int8" and result["calibration_frames"] == 4
    assert abs(result["fp32_iou"] - result["int8_iou"]) <= 0.01
    runner = load_openvino(out)
    assert runner.precision == "int8" and read_ir_meta(out).extra["openvino"] == {"precision": "int8"}
    frame = frame_of(seed=1)
    reference = Predictor.from_weights(tiny_checkpoint)
    int8 = Predictor.from_weights(out, precision="int8")
    assert np.abs(int8.probability(frame) - reference.probability(frame)).max() < 0.2


def test_int8_that_loses_accuracy_is_refused_and_nothing_written(
    tiny_checkpoint, synthetic_root, tmp_path, capsys, monkeypatch
):
    import clvit.openvino_ir

    monkeypatch.setattr(clvit.openvino_ir, "quantise_int8", lambda model, frames: model)  # NNCF is slow
    out = tmp_path / "q.xml"
    status = main(
        [
            "export",
            "--weights",
            str(tiny_checkpoint),
            "--out",
            str(out),
            "--int8",
            "--calibrate",
            str(synthetic_root),
            "--calibration-frames",
            "2",
            "--check-data",
            str(synthetic_root),
            "--check-sites",
            "mexico",
            "--max-iou-drop",
            "-1",
        ]
    )
    assert status == 2
    assert "below fp32" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_bad_inputs(tiny_checkpoint, tmp_path, capsys):
    assert main(["export", "--weights", str(tiny_checkpoint), "--out", str(tmp_path / "q.xml"), "--int8"]) == 2
    assert "--calibrate" in capsys.readouterr().err
    (tmp_path / "lone.xml").write_text("<net/>")
    with pytest.raises(ClvitError, match="lone.bin"):
        read_ir_meta(tmp_path / "lone.xml")
    with pytest.raises(ClvitError, match="int8"):
        Predictor.from_weights(tiny_checkpoint, runtime="openvino", precision="int8")


def test_eval_runs_in_openvino_from_the_cli(tiny_checkpoint, synthetic_root, capsys):
    torch_status = main(
        ["eval", "--weights", str(tiny_checkpoint), "--data", str(synthetic_root), "--sites", "mexico", "--json"]
    )
    reference = json.loads(capsys.readouterr().out)
    status = main(
        [
            "eval",
            "--weights",
            str(tiny_checkpoint),
            "--data",
            str(synthetic_root),
            "--sites",
            "mexico",
            "--runtime",
            "openvino",
            "--precision",
            "fp32",
            "--json",
        ]
    )
    result = json.loads(capsys.readouterr().out)
    assert torch_status == status == 0
    assert (result["runtime"], result["precision"]) == ("openvino", "fp32")
    assert result["sites"]["mexico"]["iou"] == pytest.approx(reference["sites"]["mexico"]["iou"], abs=1e-3)
