"""Frames per second and CPU per frame of an OpenVINO IR on the CPU: one request on all the
model's threads (what `Predictor` runs: LATENCY hint) against several 1-thread streams with one
request in flight each (what a pipeline could keep busy), the configurations interleaved.

    python bench/openvino_streams.py --weights light960.xml --frames 40 --repeats 2
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import openvino as ov


def frames_per_s_and_cpu_ms(core, model, config: dict, requests: int, frames: int) -> tuple[float, float]:
    compiled = core.compile_model(model, "CPU", config)
    shape = tuple(compiled.input(0).shape)
    batch = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    jobs = ov.AsyncInferQueue(compiled, requests)
    for _ in range(2 * requests):  # warm-up
        jobs.start_async({0: batch})
    jobs.wait_all()
    cpu_s, wall_s = time.process_time(), time.perf_counter()
    for _ in range(frames):
        jobs.start_async({0: batch})
    jobs.wait_all()
    return frames / (time.perf_counter() - wall_s), (time.process_time() - cpu_s) * 1000 / frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", required=True, help="an OpenVINO IR (.xml)")
    parser.add_argument("--precision", default="bf16", choices=["bf16", "f32"])
    parser.add_argument("--threads", type=int, default=2, help="cores to use in all")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    core = ov.Core()
    model = core.read_model(args.weights)
    common = {"INFERENCE_PRECISION_HINT": args.precision, "INFERENCE_NUM_THREADS": args.threads}
    n = args.threads
    configurations = [
        (f"1 request, {n} threads (LATENCY)", {**common, "PERFORMANCE_HINT": "LATENCY"}, 1),
        (f"{n} streams x 1 thread, {n} requests", {**common, "NUM_STREAMS": n}, n),
    ]
    for _ in range(args.repeats):
        for name, config, requests in configurations:
            fps, cpu_ms = frames_per_s_and_cpu_ms(core, model, config, requests, args.frames)
            print(f"{name:36s} {fps:5.1f} FPS  {cpu_ms:5.1f} CPU ms per frame")


if __name__ == "__main__":
    main()
