"""Frames per second of the synthetic cave renderer (clvit.data.synth.render_frame), one process,
OpenCV held to one thread, so the number means "one core". The site styles and the broad space are
timed in the same run, so on a loaded machine their ratio still means something.

    .venv/bin/python bench/synth_speed.py [--size 960x540] [--frames 60]   (also the broad space with --truth seen)
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from clvit.bench import cpu_model  # noqa: E402,F401 - lines_speed.py imports it from here too
from clvit.data.synth import BROAD_SITE, CHALLENGE_SITE, SITES, frame_rng, render_frame  # noqa: E402
from clvit.io import parse_size  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--frames", type=int, default=60, help="frames per style (default: 60)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    size = parse_size(args.size)
    render_frame("mexico", frame_rng(0, "warmup", 0), size)  # noise bank, first-call costs
    per_style = {}
    seen = f"{BROAD_SITE}, truth seen"
    runs = [(style, style, "rope") for style in SITES + (CHALLENGE_SITE, BROAD_SITE)] + [(seen, BROAD_SITE, "seen")]
    for label, style, truth in runs:
        wall, cpu = [], []
        for i in range(args.frames):
            rng = frame_rng(1, style, i)
            t0, c0 = time.perf_counter(), time.process_time()
            render_frame(style, rng, size, truth=truth)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        per_style[label] = {
            "ms_median": round(1000 * float(np.median(wall)), 1),
            "ms_p90": round(1000 * float(np.percentile(wall, 90)), 1),
            "cpu_ms_median": round(1000 * float(np.median(cpu)), 1),
        }
    # CPU time too: on a shared machine the wall clock also counts other people's work
    presets = [v for k, v in per_style.items() if k not in (BROAD_SITE, seen)]
    wall_ms = float(np.mean([v["ms_median"] for v in presets]))
    cpu_ms = float(np.mean([v["cpu_ms_median"] for v in presets]))
    broad = per_style[BROAD_SITE]
    result = {
        "size": list(size),
        "frames_per_style": args.frames,
        "per_style": per_style,
        "frames_per_second": round(1000 / wall_ms, 1),
        "frames_per_cpu_second": round(1000 / cpu_ms, 1),
        "broad_frames_per_second": round(1000 / broad["ms_median"], 1),
        "broad_frames_per_cpu_second": round(1000 / broad["cpu_ms_median"], 1),
        "broad_cost_vs_site_styles": round(broad["cpu_ms_median"] / cpu_ms, 2),
        # the mask of what can be seen renders every frame twice (clvit synth --truth seen)
        "seen_truth_cost_vs_broad": round(per_style[seen]["cpu_ms_median"] / broad["cpu_ms_median"], 2),
        "nproc": os.cpu_count(),
        "cpu": cpu_model(),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for style, v in per_style.items():
            print(
                f"{style:<10} median {v['ms_median']:6.1f} ms  p90 {v['ms_p90']:6.1f} ms  "
                f"cpu median {v['cpu_ms_median']:6.1f} ms"
            )
        print(
            f"site styles: {result['frames_per_second']} frames/s wall, {result['frames_per_cpu_second']} frames "
            f"per CPU second; broad: {result['broad_frames_per_second']} frames/s wall, "
            f"{result['broad_frames_per_cpu_second']} per CPU second ({result['broad_cost_vs_site_styles']}x the CPU "
            f"time of a site-style frame; with --truth seen {result['seen_truth_cost_vs_broad']}x broad) "
            f"at {size[0]}x{size[1]}, one core "
            f"({result['cpu']}, nproc {result['nproc']}, load {result['load_average_1min']})"
        )


if __name__ == "__main__":
    main()
