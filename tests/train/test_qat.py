"""Quantisation-aware fine-tuning: `clvit export --int8 --qat` writes an int8 IR that loads with
--weights and gives PyTorch fp32's mask, passes through the same accuracy check as PTQ, and
refuses bad input with one line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

pytest.importorskip("openvino")
pytest.importorskip("nncf")

from clvit.cli import main  # noqa: E402
from clvit.inference import Predictor  # noqa: E402
from clvit.openvino_ir import load_openvino, read_ir_meta  # noqa: E402
from clvit.train.qat import distillation_loss  # noqa: E402


def frame_of(size=(128, 72), seed=3):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 60, (size[1], size[0], 3), dtype=np.uint8)
    image[30:36, :, :] = 230  # a bright horizontal band: something for the model to respond to
    return image


def export_args(weights, out, root, *extra):
    return [
        "export",
        "--weights",
        str(weights),
        "--out",
        str(out),
        "--int8",
        "--qat",
        "--calibrate",
        str(root / "florida" / "images"),
        "--calibration-frames",
        "4",
        *extra,
    ]


def test_distillation_loss_is_the_kl_divergence_worked_by_hand():
    teacher = torch.zeros(1, 1, 2, 2)  # probability 0.5
    assert distillation_loss(teacher, teacher).item() == pytest.approx(0.0, abs=1e-7)
    student = torch.full((1, 1, 2, 2), math.log(3.0))  # probability 0.75
    assert distillation_loss(student, teacher).item() == pytest.approx(0.5 * math.log(4 / 3), rel=1e-5)


def test_qat_ir_loads_as_weights_and_gives_the_fp32_mask(tiny_checkpoint, synthetic_root, tmp_path, capsys):
    """Two fine-tuning steps (the loop, not its effect, is what a test can afford), checked on
    mexico. Tolerances measured on this tiny untrained model: the largest probability difference
    to PyTorch fp32 over these frames was 0.09-0.10 (0.15 at 10x the learning rate), and 98 %
    of the mask's pixels agreed (its probabilities sit near the threshold in many places)."""
    out = tmp_path / "qat.xml"
    args = export_args(tiny_checkpoint, out, synthetic_root, "--qat-steps", "2")
    # an untrained model's IoU (~0.06) moves by a point for a few pixels: the check runs, and
    # whether it refuses is the next test's business
    args += ["--check-data", str(synthetic_root), "--check-sites", "mexico", "--max-iou-drop", "100", "--json"]
    assert main(args) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)  # one JSON document: NNCF's log went to stderr
    assert result["quantisation"] == "qat" and result["qat_steps"] == 2 and result["precision"] == "int8"
    assert 0 <= result["int8_iou"] <= 1 and 0 <= result["fp32_iou"] <= 1
    assert "qat step 1: distillation loss" in captured.err
    meta = read_ir_meta(out)
    assert meta.extra["openvino"] == {"precision": "int8"} and (meta.width, meta.height) == (128, 72)
    assert load_openvino(out).precision == "int8"
    # OpenVINO made int8 layers of it: FakeQuantize nodes in the IR
    assert "FakeQuantize" in out.read_text()
    reference = Predictor.from_weights(tiny_checkpoint)
    int8 = Predictor.from_weights(out, precision="int8")
    assert int8.runtime == "openvino"
    for seed in range(3):
        frame = frame_of(seed=seed)
        diff = np.abs(int8.probability(frame) - reference.probability(frame)).max()
        assert diff < 0.2, (seed, diff)
        assert (int8.mask(frame) == reference.mask(frame)).mean() > 0.95


def test_qat_that_loses_accuracy_is_refused_and_nothing_written(
    tiny_checkpoint, synthetic_root, tmp_path, capsys, monkeypatch
):
    import clvit.train.qat

    # the check is what is tested: the fp32 model itself stands in for the fine-tuned one
    monkeypatch.setattr(clvit.train.qat, "fine_tune_quantised", lambda model, frames, params, log: model)
    args = export_args(tiny_checkpoint, tmp_path / "q.xml", synthetic_root)
    args += ["--check-data", str(synthetic_root), "--check-sites", "mexico", "--max-iou-drop", "-1"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "int8 (qat) falls" in err and "below fp32 on mexico" in err and "--qat-steps" in err
    assert list(tmp_path.iterdir()) == []


def test_bad_inputs_give_one_error_line(tiny_checkpoint, synthetic_root, tmp_path, capsys):
    out = tmp_path / "q.xml"
    assert main(["export", "--weights", str(tiny_checkpoint), "--out", str(out), "--qat"]) == 2
    assert "--int8" in capsys.readouterr().err
    assert main(["export", "--weights", str(tiny_checkpoint), "--out", str(tmp_path / "q.onnx"), "--qat"]) == 2
    assert "--qat is for --int8" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(export_args(tiny_checkpoint, out, synthetic_root)[:-4] + ["--calibrate", str(empty)]) == 2
    assert "no images to calibrate on" in capsys.readouterr().err
    # an exported model, not a checkpoint
    ir = tmp_path / "fp32.xml"
    assert main(["export", "--weights", str(tiny_checkpoint), "--out", str(ir)]) == 0
    capsys.readouterr()
    assert main(export_args(ir, out, synthetic_root)) == 2
    assert "not an exported model" in capsys.readouterr().err
    # a .safetensors file that is no clvit checkpoint (no metadata)
    from safetensors.torch import save_file

    stranger = tmp_path / "stranger.safetensors"
    save_file({"w": torch.zeros(2)}, str(stranger))
    assert main(export_args(stranger, out, synthetic_root)) == 2
    assert "not a clvit checkpoint" in capsys.readouterr().err
    assert not out.exists()


def test_nncf_logs_to_stderr_not_to_the_json_on_stdout():
    import logging
    import sys

    from clvit.train.qat import nncf_module

    nncf_module()
    streams = [h.stream for h in logging.getLogger("nncf").handlers if isinstance(h, logging.StreamHandler)]
    assert streams and all(s not in (sys.stdout, sys.__stdout__) for s in streams)
