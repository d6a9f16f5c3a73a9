"""int8 and bf16 for clvit-light on this CPU: faster than fp32 ONNX Runtime, and as accurate?

    .venv/bin/python bench/precision_speed.py --weights runs/quality/clvit-light/last.safetensors \
        --data runs/quality/data --threads 2

Times, at 960x540 batch 1, interleaved (round robin, fastest of --runs each):
  ort-fp32    ONNX Runtime, fp32 (what `clvit bench --runtime onnx` runs)
  ort-int8    ONNX Runtime, static int8 (QDQ, per-channel weights, calibrated on held-out frames)
  torch-fp32  PyTorch eager, BN fused, channels-last (clvit.optimize.optimize_for_cpu)
  torch-bf16  the same in bfloat16 (AMX/AVX-512 BF16 through oneDNN)
and, with --weights/--data, the mask IoU and tolerance F1 of each on the held-out site at the
checkpoint's own size, next to fp32's. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _session(path: Path, threads: int):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def int8_model(fp32_path: Path, out_path: Path, calibration: list[np.ndarray]) -> Path:
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quant_pre_process,
        quantize_static,
    )

    class Frames(CalibrationDataReader):
        def __init__(self):
            self.left = iter(calibration)

        def get_next(self):
            batch = next(self.left, None)
            return None if batch is None else {"image": batch}

    prepared = out_path.with_suffix(".pre.onnx")
    quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
    quantize_static(
        str(prepared),
        str(out_path),
        Frames(),
        quant_format=QuantFormat.QDQ,
        per_channel=True,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
    )
    return out_path


def runners(model, size, threads: int, tmp: Path, calibration: list[np.ndarray]) -> dict:
    """name -> function(batch float32 NCHW numpy) -> logits numpy, for one input size."""
    from clvit.export import export_onnx
    from clvit.optimize import optimize_for_cpu

    width, height = size
    fp32 = export_onnx(model, tmp / f"fp32_{width}.onnx", size=size)
    int8 = int8_model(fp32, tmp / f"int8_{width}.onnx", calibration)
    sessions = {"ort-fp32": _session(fp32, threads), "ort-int8": _session(int8, threads)}
    fast = optimize_for_cpu(model)
    fast_bf16 = optimize_for_cpu(model).to(torch.bfloat16)

    def torch_runner(net, dtype):
        def run(batch):
            with torch.inference_mode():
                return net(torch.from_numpy(batch).to(dtype)).float().numpy()

        return run

    out = {name: (lambda batch, s=s: s.run(None, {"image": batch})[0]) for name, s in sessions.items()}
    out["torch-fp32"] = torch_runner(fast, torch.float32)
    out["torch-bf16"] = torch_runner(fast_bf16, torch.bfloat16)
    return out


def time_interleaved(fns: dict, batch: np.ndarray, runs: int) -> dict:
    best = {name: float("inf") for name in fns}
    for fn in fns.values():
        fn(batch)
    for _ in range(runs):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn(batch)
            best[name] = min(best[name], time.perf_counter() - t0)
    return {name: round(1000 * s, 1) for name, s in best.items()}


def main() -> None:
    from clvit.checkpoint import ModelMeta, load_model
    from clvit.data.dataset import find_samples
    from clvit.inference import Predictor
    from clvit.io import read_image, read_mask
    from clvit.metrics import SegmentationScores
    from clvit.models import create_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", help="a trained clvit-light checkpoint (for the accuracy columns)")
    ap.add_argument("--data", help="dataset root with the held-out site")
    ap.add_argument("--site", default="mexico")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    if args.weights:
        model, meta = load_model(args.weights)
    else:
        model, meta = create_model("clvit-light"), None
    model.eval()
    samples = find_samples(args.data, [args.site]) if args.data else []

    def normalised(image, size):
        """The frame as the predictor feeds it to the model, at `size`."""
        sized = dataclasses.replace(meta or ModelMeta(model="clvit-light"), width=size[0], height=size[1])
        return Predictor(None, sized).preprocess(image)[None]

    report = {"threads": args.threads, "size": "960x540"}
    with tempfile.TemporaryDirectory(prefix="clvit-precision-") as tmp:
        tmp = Path(tmp)
        rng = np.random.default_rng(0)
        calib_full = [normalised(read_image(s.image), (960, 540)) for s in samples[:8]] or [
            rng.standard_normal((1, 3, 540, 960), dtype=np.float32) for _ in range(4)
        ]
        full = runners(model, (960, 540), args.threads, tmp, calib_full)
        report["latency_ms"] = time_interleaved(full, calib_full[0], args.runs)
        report["fps"] = {k: round(1000 / v, 2) for k, v in report["latency_ms"].items()}
        if meta and samples:
            size = (meta.width, meta.height)
            calib = [normalised(read_image(s.image), size) for s in samples[:8]]
            scores = {}
            for name, fn in runners(model, size, args.threads, tmp, calib).items():
                predictor = Predictor(fn, meta, name)
                acc = SegmentationScores()
                for s in samples:
                    acc.update(predictor.mask(read_image(s.image)), read_mask(s.mask))
                result = acc.result()
                scores[name] = {k: round(result[k], 4) for k in ("iou", "tolerance_f1")}
            report[f"{args.site}_at_{size[0]}x{size[1]}"] = scores
    print(json.dumps(report))


if __name__ == "__main__":
    main()
