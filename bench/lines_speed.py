"""Milliseconds of caveline post-processing (clvit.lines.detect_lines) per mask, one process,
OpenCV held to one thread, so the number means "one core".

    .venv/bin/python bench/lines_speed.py [--size 960x540] [--masks 40] [--json]

Masks: the synthetic renderer's caveline masks (binary, as a labelled frame looks), the same
masks degraded the way a model's output is (a blurred probability map with gaps, blobs, a
fainter parallel shadow, salt noise), and an empty mask.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from clvit.data.synth import SITES, frame_rng, render_frame  # noqa: E402
from clvit.io import parse_size  # noqa: E402
from clvit.lines import detect_lines  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from synth_speed import cpu_model  # noqa: E402


def degrade(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A model-like probability map from a clean binary mask."""
    h, w = mask.shape
    prob = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.5) * 0.95
    shadow = np.roll(prob, (int(rng.integers(8, 20)), int(rng.integers(8, 20))), axis=(0, 1)) * 0.6
    prob = np.maximum(prob, shadow)
    for _ in range(4):  # gaps
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        cv2.circle(prob, (x, y), int(rng.integers(10, 30)), 0.0, -1)
    for _ in range(3):  # blobs
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        cv2.ellipse(
            prob,
            (x, y),
            (int(rng.integers(15, 40)), int(rng.integers(10, 30))),
            float(rng.uniform(0, 180)),
            0,
            360,
            float(rng.uniform(0.6, 1.0)),
            -1,
        )
    prob[rng.random((h, w)) < 0.002] = 0.9  # salt
    return np.clip(prob, 0, 1)


def time_masks(masks, repeat: int = 3) -> dict:
    wall, cpu = [], []
    for mask in masks:
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            detect_lines(mask)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return {
        "ms_median": round(1000 * float(np.median(wall)), 2),
        "ms_p90": round(1000 * float(np.percentile(wall, 90)), 2),
        "cpu_ms_median": round(1000 * float(np.median(cpu)), 2),
        "masks": len(masks),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--masks", type=int, default=40, help="rendered masks (spread over the site styles)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    width, height = parse_size(args.size)
    rng = np.random.default_rng(0)
    clean = [
        render_frame(SITES[i % len(SITES)], frame_rng(3, "lines", i), (width, height))[1] for i in range(args.masks)
    ]
    clean = [(m > 0).astype(np.uint8) for m in clean]
    noisy = [degrade(m, rng) for m in clean]
    detect_lines(noisy[0])  # first-call costs
    cases = {
        "rendered_binary": time_masks(clean),
        "model_like_probability": time_masks(noisy),
        "empty": time_masks([np.zeros((height, width), np.uint8)] * 10),
    }
    found = sum(detect_lines(m).dominant is not None for m in noisy)
    result = {
        "size": [width, height],
        "cases": cases,
        "noisy_with_dominant_line": f"{found}/{len(noisy)}",
        "nproc": os.cpu_count(),
        "cpu": cpu_model(),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for name, v in cases.items():
            print(
                f"{name:<24} median {v['ms_median']:6.2f} ms  p90 {v['ms_p90']:6.2f} ms  "
                f"cpu median {v['cpu_ms_median']:6.2f} ms  ({v['masks']} masks)"
            )
        print(
            f"at {width}x{height}, one core ({result['cpu']}, nproc {result['nproc']}, "
            f"load {result['load_average_1min']}); dominant line found in {found}/{len(noisy)} model-like masks"
        )


if __name__ == "__main__":
    main()
