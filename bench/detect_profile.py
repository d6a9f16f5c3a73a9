"""Where `clvit detect`'s time goes: start-up (imports, OpenVINO compile with and without its model
cache) and the CPU each stage of a frame costs, the stages run one after the other in this process.

    OMP_NUM_THREADS=2 python bench/detect_profile.py --weights light960.xml --video dive960.mp4

CPU is `time.process_time` (every thread of the process) around each stage, so a stage whose
threads spin while they wait shows it. `--torch-threads` is torch's thread count for the resize /
normalise and the logits' resize and sigmoid (`clvit detect` uses 1 with ONNX Runtime and OpenVINO).
"""

from __future__ import annotations

import time

started_s = time.perf_counter()

import argparse  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import clvit.cli.detect  # noqa: E402, F401

cli_s = time.perf_counter()
import torch  # noqa: E402

from clvit import detect  # noqa: E402
from clvit.inference import Predictor, probability_at  # noqa: E402

torch_s = time.perf_counter()
from clvit.lines import LineParams  # noqa: E402
from clvit.navigation import NavigationFilter  # noqa: E402
from clvit.openvino_ir import load_openvino  # noqa: E402

STAGES = ("decode", "resize+normalise", "model", "probability", "steer", "overlay", "video")


def compile_times_s(weights: str, precision: str, threads: int, repeats: int) -> dict:
    """Median seconds to read and compile the IR with the cache off and with it warm, alternating."""
    times: dict[str, list[float]] = {"no cache": [], "warm cache": []}
    with tempfile.TemporaryDirectory() as cache:
        os.environ["CLVIT_OPENVINO_CACHE"] = cache
        load_openvino(weights, precision, threads)  # fills it
        for _ in range(repeats):
            for name, folder in (("no cache", ""), ("warm cache", cache)):
                os.environ["CLVIT_OPENVINO_CACHE"] = folder
                start = time.perf_counter()
                load_openvino(weights, precision, threads)
                times[name].append(time.perf_counter() - start)
    os.environ.pop("CLVIT_OPENVINO_CACHE")
    return {name: statistics.median(values) for name, values in times.items()}


def stage_cpu_ms(predictor, video: str, frames: int, warmup: int) -> dict:
    source = detect.open_source(video)
    line_params = replace(LineParams(), probability_threshold=predictor.meta.threshold)
    navigation = NavigationFilter()
    cpu = dict.fromkeys(STAGES, 0.0)
    with tempfile.TemporaryDirectory() as tmp:
        out = detect.OverlayVideo(Path(tmp) / "overlay.mp4", source.fps or 30.0)
        for i, frame in enumerate(source.frames()):
            if i == warmup + frames:
                break
            ticks = [time.process_time()]
            batch = predictor.preprocess(frame.image)[None]
            ticks.append(time.process_time())
            logits = predictor._run_logits(batch)
            ticks.append(time.process_time())
            size = frame.image.shape[:2]
            probability = probability_at(logits[0], size)
            ticks.append(time.process_time())
            steering = detect.steer(probability, line_params, navigation)
            ticks.append(time.process_time())
            overlay = detect.draw_overlay(
                frame.image, steering.mask, steering.lines, steering.navigation, steering.followed
            )
            ticks.append(time.process_time())
            out.write(overlay)
            ticks.append(time.process_time())
            if i >= warmup:
                for stage, a, b in zip(STAGES[1:], ticks[:-1], ticks[1:], strict=True):
                    cpu[stage] += (b - a) * 1000 / frames
        out.close()
    source.close()
    start = time.process_time()  # decoding alone, on the same frames
    source = detect.open_source(video)
    for i, _ in enumerate(source.frames()):
        if i + 1 == frames:
            break
    source.close()
    cpu["decode"] = (time.process_time() - start) * 1000 / frames
    return cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", required=True, help="an OpenVINO IR (.xml)")
    parser.add_argument("--video", required=True)
    parser.add_argument("--precision", default="bf16")
    parser.add_argument("--threads", type=int, default=2, help="the model's threads")
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--frames", type=int, default=70)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5, help="compiles of each kind")
    args = parser.parse_args()
    print(f"import clvit.cli: {cli_s - started_s:.2f} s, torch + clvit.detect/inference: {torch_s - cli_s:.2f} s")
    for name, seconds in compile_times_s(args.weights, args.precision, args.threads, args.repeats).items():
        print(f"read + compile, {name}: {seconds:.2f} s (median of {args.repeats})")
    os.environ["CLVIT_OPENVINO_CACHE"] = ""
    predictor = Predictor.from_weights(args.weights, threads=args.threads, precision=args.precision)
    torch.set_num_threads(args.torch_threads)
    cpu = stage_cpu_ms(predictor, args.video, args.frames, args.warmup)
    print(f"CPU ms per frame, torch on {args.torch_threads} thread(s), model on {args.threads}:")
    for stage in STAGES:
        print(f"  {stage:18s} {cpu[stage]:6.1f}")
    print(f"  {'total':18s} {sum(cpu.values()):6.1f}")


if __name__ == "__main__":
    main()
