"""Quantisation-aware fine-tuning (NNCF): a trained fp32 model -> a fake-quantised copy that keeps
its accuracy in int8, for `clvit export --int8 --qat`.

    >>> from clvit.train.qat import QatParams, fine_tune_quantised
    >>> qmodel = fine_tune_quantised(model, frames, QatParams(steps=300))        # doctest: +SKIP

1. quantise   `nncf.quantize` on the PyTorch model, calibrated on the frames: fake-quantise ops
              where post-training quantisation puts them (MIXED preset: symmetric weights,
              asymmetric activations), with ranges from the frames' statistics.
2. fine-tune  `steps` AdamW steps on batches of those frames (randomly mirrored), the loss how
              far the quantised model's probabilities are from the fp32 model's. The
              fp32 model is the teacher, so no labels are needed: the frames PTQ calibrates on
              are enough, and what is learnt is exactly what the int8 check measures (int8
              agreeing with fp32). Weights and quantiser ranges both learn; batch norm and
              dropout stay in eval mode, since a few hundred steps at batch 8 would only add
              noise to the running statistics.
3. convert    (clvit.openvino_ir.export_int8_checked) `ov.convert_model` traces the result;
              each fake-quantise op becomes an OpenVINO FakeQuantize node, run in int8.

The loss is the per-pixel KL divergence of the quantised model's Bernoulli from the fp32
model's: BCE against the teacher's probabilities less the teacher's own entropy (the same
gradient; 0 when they agree). Hand-worked: teacher probability 0.5, student 0.75 (logit ln 3):
0.5 ln(0.5/0.75) + 0.5 ln(0.5/0.25) = 0.5 ln(4/3) ≈ 0.1438.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..errors import ClvitError

if TYPE_CHECKING:  # torch is imported where it is used, so `clvit export` builds its flags from QatParams at once
    import numpy as np
    import torch

# NNCF compiles a small C++ extension for its fake-quantise ops on first use; on a 2-core machine
# that takes over a minute, and its default 60 s limit, when hit, leaves a lock file behind that
# makes the next run wait and fail as well.
os.environ.setdefault("NNCF_EXTENSION_LOAD_TIMEOUT", "900")


@dataclass(frozen=True)
class QatParams:
    steps: int = 300
    lr: float = 1e-5  # NNCF's advice for QAT: the model is trained, only the rounding is to absorb
    batch: int = 8
    seed: int = 0


def nncf_module():
    """nncf, its log sent to stderr: NNCF logs to stdout, where `--json` writes its document."""
    try:
        import nncf
    except ImportError:
        raise ClvitError("int8 quantisation needs the nncf package (pip install 'clvit[int8]')") from None
    for handler in logging.getLogger("nncf").handlers:
        if isinstance(handler, logging.StreamHandler) and handler.stream in (sys.stdout, sys.__stdout__):
            handler.setStream(sys.stderr)
    return nncf


def quantise_torch(model: torch.nn.Module, calibration: Sequence[torch.Tensor]) -> torch.nn.Module:
    """Step 1: a fake-quantised copy of `model` (eval mode), calibrated on (1,3,H,W) frames."""
    from ..optimize import for_onnx_runtime

    nncf = nncf_module()
    if not len(calibration):
        raise ClvitError("int8 quantisation needs calibration frames (none given)")
    # the export graph (for_onnx_runtime), so the quantisers sit where PTQ puts them on the IR
    model = for_onnx_runtime(getattr(model, "module", model).cpu().eval())
    with contextlib.redirect_stdout(sys.stderr):  # NNCF's progress bars are not our output
        return nncf.quantize(
            model,
            nncf.Dataset(list(calibration)),
            subset_size=len(calibration),
            preset=nncf.QuantizationPreset.MIXED,
            # as for PTQ: bias correction fails on the refiner's per-image conv
            advanced_parameters=nncf.AdvancedQuantizationParameters(disable_bias_correction=True),
        )


def distillation_loss(student_logits: torch.Tensor, teacher_logits: torch.Tensor) -> torch.Tensor:
    """Mean per-pixel KL divergence of the student's caveline probability from the teacher's."""
    import torch
    import torch.nn.functional as F

    teacher = torch.sigmoid(teacher_logits)
    entropy = F.binary_cross_entropy_with_logits(teacher_logits, teacher)
    return F.binary_cross_entropy_with_logits(student_logits, teacher) - entropy


def fine_tune_quantised(
    model: torch.nn.Module, frames: Sequence[np.ndarray], params: QatParams = QatParams(), log=None
) -> torch.nn.Module:
    """Steps 1-2: the fake-quantised copy of `model` after `params.steps` steps of distillation
    on `frames` (normalised (1,3,H,W) float32 at the size to train at). `log(step, loss)` is
    called every 25 steps and at the last."""
    import numpy as np
    import torch

    teacher = getattr(model, "module", model).cpu().eval()
    student = quantise_torch(teacher, [torch.from_numpy(f) for f in frames])
    student.eval()  # batch norm and dropout frozen (see the module docstring)
    # every frame and its mirror image, with the teacher's logits worked out once
    inputs = torch.from_numpy(np.concatenate(list(frames)))
    inputs = torch.cat([inputs, inputs.flip(-1)])
    with torch.no_grad():
        targets = torch.cat([teacher(x) for x in inputs.split(params.batch)])
    optimiser = torch.optim.AdamW(student.parameters(), lr=params.lr, weight_decay=0.0)
    generator = torch.Generator().manual_seed(params.seed)
    for step in range(params.steps):
        pick = torch.randint(len(inputs), (min(params.batch, len(inputs)),), generator=generator)
        loss = distillation_loss(student(inputs[pick]), targets[pick])
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        if log is not None and (step % 25 == 0 or step == params.steps - 1):
            log(step, loss.item())
    return student.eval()
