"""What this CPU can do at most: measured fp32 GFLOP/s of a large matmul and a large 3x3 conv.

    .venv/bin/python bench/peak_gflops.py --threads 2

These are the ceilings that BENCHMARKS.md compares each model's GFLOPs x FPS against. On a
shared machine they read low in the same way the model timings do, so run them together.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import torch.nn.functional as F


def best_gflops(fn, flops: float, repeats: int) -> float:
    """GFLOP/s of the fastest of `repeats` calls (the fastest is the least disturbed by others)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return flops / best / 1e9


def measure(threads: int, repeats: int = 5) -> dict:
    torch.set_num_threads(threads)
    n = 2048
    a, b = torch.randn(n, n), torch.randn(n, n)
    matmul = best_gflops(lambda: a @ b, 2 * n**3, repeats)
    # a decoder-like conv: 128 -> 128 channels, 3x3, at 240x135
    x, w = torch.randn(1, 128, 136, 240), torch.randn(128, 128, 3, 3)
    conv_flops = 2 * 128 * 128 * 9 * 136 * 240
    with torch.inference_mode():
        conv = best_gflops(lambda: F.conv2d(x, w, padding=1), conv_flops, repeats)
    result = {"threads": threads, "matmul_fp32_gflops": round(matmul, 1), "conv3x3_fp32_gflops": round(conv, 1)}
    if hasattr(torch, "bfloat16"):
        a16, b16 = a.bfloat16(), b.bfloat16()
        result["matmul_bf16_gflops"] = round(best_gflops(lambda: a16 @ b16, 2 * n**3, repeats), 1)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(json.dumps(measure(args.threads, args.repeats)))


if __name__ == "__main__":
    main()
