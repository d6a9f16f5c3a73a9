"""What a checkpoint keeps when it runs at a smaller input than it was trained at, and what that
buys in speed: the choice a user makes when the shipped model (640x360) is short of camera rate.

For each --sizes WxH:
- accuracy: `clvit experiment generalise`'s frames (seed 0: the held-out families, the broad
  validation frames and the site styles, rendered at the checkpoint's own size), the model run at
  WxH (frames resized to it, logits resized back) and scored as generalise scores;
- speed: the checkpoint exported to an OpenVINO IR at WxH (`clvit export --size WxH`), then
  `clvit detect` on a rendered 960x540 video, the sizes in turn for --rounds rounds: FPS once
  running and wall seconds from process start (`clvit detect --input-size WxH` on the checkpoint
  runs the same model, after an export in memory).

    OMP_NUM_THREADS=1 .venv/bin/python bench/input_size.py --out /tmp/insize --sizes 320x180,480x270,640x360

Rendered data only. Speed wants a quiet machine (the ratios between sizes in one run are what to keep).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from clvit.checkpoint import read_meta  # noqa: E402
from clvit.cli._common import size_arg  # noqa: E402
from clvit.data.synth import write_dataset  # noqa: E402
from clvit.experiments.generalise import DEFAULT_FAMILIES, VAL_SITE, generalise, score_site  # noqa: E402
from clvit.inference import Predictor  # noqa: E402
from clvit.io import read_image, write_json  # noqa: E402
from clvit.shipped import SHIPPED_WEIGHTS  # noqa: E402


def render_video(folder: Path, frames: int, fps: float = 15.0) -> Path:
    """`frames` rendered mexico frames at 960x540 (seed 4242) as an MP4."""
    write_dataset(folder / "video-frames", ["mexico"], per_site=frames, size=(960, 540), seed=4242, progress=False)
    video = folder / "dive960.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (960, 540))
    for image in sorted((folder / "video-frames" / "mexico" / "images").iterdir()):
        writer.write(cv2.cvtColor(read_image(image), cv2.COLOR_RGB2BGR))
    writer.release()
    return video


def clvit(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "clvit", *args], capture_output=True, text=True, check=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--weights", default=str(SHIPPED_WEIGHTS))
    ap.add_argument("--sizes", default="320x180,480x270,640x360")
    ap.add_argument("--test-frames", type=int, default=30)
    ap.add_argument("--presets", type=int, default=100, help="frames of each site style (default %(default)s)")
    ap.add_argument("--measure", default="accuracy,speed", help="accuracy, speed or both (default %(default)s)")
    ap.add_argument("--rounds", type=int, default=3, help="speed rounds (default %(default)s)")
    ap.add_argument("--video-frames", type=int, default=150)
    ap.add_argument("--threads", type=int, default=2, help="threads of clvit detect (default %(default)s)")
    args = ap.parse_args()
    out = Path(args.out)
    sizes = [size_arg(s) for s in args.sizes.split(",")]
    meta = read_meta(args.weights)
    summary: dict = {"command": " ".join(sys.argv), "weights": args.weights, "trained_at": [meta.width, meta.height]}

    measure = args.measure.split(",")
    if "accuracy" in measure:
        summary["accuracy"] = accuracy(out / "frames", args, meta, sizes)
    if "speed" in measure:
        summary["speed"] = speed(out, args, sizes)
        summary["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    write_json(out / "summary.json", summary)
    print(json.dumps(summary, indent=1))


def accuracy(data_run: Path, args, meta, sizes) -> dict:
    """generalise's frames, rendered (and scored) at the checkpoint's size, scored at each size."""
    if not (data_run / "generalise.json").exists():
        generalise(
            data_run,
            size=(meta.width, meta.height),
            train_frames=1,
            val_frames=args.test_frames,
            test_frames=args.test_frames,
            presets=args.presets,
            weights=args.weights,
        )
    sets = {name: data_run / "data" for name in (*DEFAULT_FAMILIES, VAL_SITE)}
    sets.update({name: data_run / "preset-test" for name in ("florida", "mexico", "spain")})
    scores = {}
    for width, height in sizes:
        predictor = Predictor.from_weights(args.weights, size=(width, height))  # what --input-size runs
        row = scores[f"{width}x{height}"] = {name: score_site(d, name, predictor)["model"] for name, d in sets.items()}
        print(f"{width}x{height}: " + "  ".join(f"{name} {s['iou']:.3f}" for name, s in row.items()), flush=True)
    return scores


def speed(out: Path, args, sizes) -> dict:
    """`clvit detect` on a rendered video with the checkpoint exported at each size, in turn."""
    video = out / "dive960.mp4"
    if not video.exists():
        video = render_video(out, args.video_frames)
    irs = {}
    for width, height in sizes:
        ir = out / f"model-{width}x{height}.xml"
        if not ir.exists():
            clvit("export", "--weights", args.weights, "--out", str(ir), "--size", f"{width}x{height}")
        irs[f"{width}x{height}"] = ir
    times: dict = {name: {"fps": [], "wall_s": []} for name in irs}
    for _ in range(args.rounds):
        for name, ir in irs.items():
            t0 = time.perf_counter()
            run = clvit(
                "detect", str(video), "--weights", str(ir), "--threads", str(args.threads),
                "--no-frame-images", "--out", str(out / f"detect-{name}"), "--overwrite", "--json",
            )  # fmt: skip
            times[name]["wall_s"].append(round(time.perf_counter() - t0, 1))
            times[name]["fps"].append(json.loads(run.stdout)["fps"])
            print(f"{name}: {times[name]['fps'][-1]} FPS, {times[name]['wall_s'][-1]} s", flush=True)
    return times


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
