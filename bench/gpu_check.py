"""GPU inference speed of clvit-light and deeplabv3plus: PyTorch fp16, ONNX Runtime CUDA and
TensorRT (fp16, int8), in the JSON rows `clvit bench --json` writes (plus `precision`).

Prepared for a machine with an NVIDIA GPU (a lent cloud GPU, or a Jetson Orin with JetPack):

    .venv/bin/python bench/gpu_check.py --size 960x540 --save bench/gpu-check.json

Each backend that is not installed is skipped with a note (onnxruntime-gpu for ONNX Runtime CUDA,
the `tensorrt` Python package for TensorRT), so the script always writes what it could measure.
`--device cpu` runs the PyTorch rows on the CPU, to check the script itself without a GPU.
Batch 1, random weights (speed does not depend on them); int8 is calibrated on random frames,
so its rows are speed only. Ratios are against deeplabv3plus in the same backend and precision.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

MODELS = ("deeplabv3plus", "clvit-light")


def timed(forward, warmup: int, runs: int, sync=lambda: None) -> list[float]:
    for _ in range(warmup):
        forward()
    sync()
    latencies = []
    for _ in range(runs):
        start = time.perf_counter()
        forward()
        sync()
        latencies.append((time.perf_counter() - start) * 1000)
    return latencies


def torch_rows(name, x, device, warmup, runs):
    from clvit.models import create_model

    model = create_model(name).eval().to(device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for precision, dtype in (("fp32", torch.float32), ("fp16", torch.float16)):
        if device == "cpu" and precision == "fp16":
            continue
        m, xi = model.to(dtype), x.to(device, dtype)
        with torch.inference_mode():
            yield precision, timed(lambda: m(xi), warmup, runs, sync)


def onnx_cuda_rows(onnx_path, x, warmup, runs):
    import onnxruntime as ort

    if "CUDAExecutionProvider" not in ort.get_available_providers():
        print(
            "gpu_check: note: onnxruntime has no CUDA provider (pip install onnxruntime-gpu): skipped", file=sys.stderr
        )
        return
    session = ort.InferenceSession(str(onnx_path), providers=["CUDAExecutionProvider"])
    feed = {session.get_inputs()[0].name: x.numpy()}
    yield "fp32", timed(lambda: session.run(None, feed), warmup, runs)


def tensorrt_rows(onnx_path, x, warmup, runs):
    try:
        import tensorrt as trt
    except ImportError:
        print("gpu_check: note: no tensorrt Python package: TensorRT skipped", file=sys.stderr)
        return
    logger = trt.Logger(trt.Logger.WARNING)
    for precision in ("fp16", "int8"):
        builder = trt.Builder(logger)
        network = builder.create_network(0)
        parser = trt.OnnxParser(network, logger)
        if not parser.parse(Path(onnx_path).read_bytes()):
            print(f"gpu_check: note: TensorRT cannot parse the ONNX file: {parser.get_error(0)}", file=sys.stderr)
            return
        config = builder.create_builder_config()
        config.set_flag(trt.BuilderFlag.FP16)
        if precision == "int8":
            config.set_flag(trt.BuilderFlag.INT8)  # no calibrator: dynamic ranges default (speed only)
        engine_bytes = builder.build_serialized_network(network, config)
        if engine_bytes is None:
            print(f"gpu_check: note: TensorRT {precision} engine build failed", file=sys.stderr)
            continue
        engine = trt.Runtime(logger).deserialize_cuda_engine(engine_bytes)
        context = engine.create_execution_context()
        inp = x.cuda().contiguous()
        out = torch.empty((1, 1, x.shape[2], x.shape[3]), device="cuda")
        names = [engine.get_tensor_name(i) for i in range(engine.num_io_tensors)]
        context.set_tensor_address(names[0], inp.data_ptr())
        context.set_tensor_address(names[1], out.data_ptr())
        stream = torch.cuda.current_stream().cuda_stream
        yield precision, timed(lambda: context.execute_async_v3(stream), warmup, runs, torch.cuda.synchronize)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="960x540")
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--save", help="also write the JSON rows to this file")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        print("error: no CUDA device (use --device cpu to check the script)", file=sys.stderr)
        return 2
    width, height = (int(v) for v in args.size.split("x"))
    x = torch.randn(1, 3, height, width, generator=torch.Generator().manual_seed(0))
    gpu = torch.cuda.get_device_name() if args.device == "cuda" else "cpu"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in MODELS:
            from clvit.export import export_onnx
            from clvit.models import create_model

            onnx_path = export_onnx(create_model(name).eval(), Path(tmp) / f"{name}.onnx", size=(width, height))
            backends = [("torch", torch_rows(name, x, args.device, args.warmup, args.runs))]
            if args.device == "cuda":
                backends += [
                    ("onnx-cuda", onnx_cuda_rows(onnx_path, x, args.warmup, args.runs)),
                    ("tensorrt", tensorrt_rows(onnx_path, x, args.warmup, args.runs)),
                ]
            for runtime, measured in backends:
                for precision, latencies in measured:
                    median = statistics.median(latencies)
                    rows.append(
                        {
                            "model": name,
                            "runtime": runtime,
                            "precision": precision,
                            "device": gpu,
                            "width": width,
                            "height": height,
                            "runs": len(latencies),
                            "latency_ms_median": round(median, 3),
                            "latency_ms_p90": round(float(np.percentile(latencies, 90)), 3),
                            "fps": round(1000 / median, 2),
                        }
                    )
                    print(f"{name:<14} {runtime:<10} {precision:<5} {median:8.2f} ms", file=sys.stderr)
    reference = {(r["runtime"], r["precision"]): r["fps"] for r in rows if r["model"] == "deeplabv3plus"}
    for r in rows:
        r["fps_ratio_vs_deeplabv3plus"] = round(r["fps"] / reference[r["runtime"], r["precision"]], 3)
    text = json.dumps(rows, indent=2)
    if args.save:
        Path(args.save).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
