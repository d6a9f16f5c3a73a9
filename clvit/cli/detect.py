"""`clvit lines`, `clvit detect` and `clvit export`."""

from __future__ import annotations

import argparse
import json
import tempfile


def add_commands(sub) -> None:
    p = sub.add_parser(
        "lines", help="turn caveline masks into lines (Hough, merging, voting)",
        description="Post-process caveline masks (paper Sec. III-C.5): candidate segments by the "
        "probabilistic Hough transform, iterative merging of nearly parallel close segments, and "
        "voting with non-maxima suppression that yields the dominant caveline plus the other lines "
        "(junctions, T-joins). angle_deg is measured from the +x axis (x right, y down) in [0, 180); "
        "offset_px is the signed distance from the image centre to the line, positive when the "
        "centre lies right of the line's direction (cos a, sin a).",
        epilog="example: clvit lines out/masks --json > lines.jsonl",
    )
    p.add_argument("paths", nargs="+", metavar="PATH", help="mask image(s) or folder(s) of masks (non-zero = caveline)")
    p.add_argument("--json", action="store_true", help="print one JSON object per mask (JSON Lines), in the order given")
    p.add_argument("--probability", action="store_true",
                   help="read grey values as probabilities (value/255) instead of binarising at > 0")
    p.add_argument("--draw", metavar="DIR", help="also write each mask with its lines drawn to DIR/<stem>.png")
    _add_param_flag(p)
    p.set_defaults(handler=run_lines)

    d = sub.add_parser(
        "detect", help="detect the caveline in images, folders, videos, a camera or ROS bags",
        description="Run a model on every frame of INPUT and write masks/, overlays/, lines.jsonl "
        "(one JSON object per frame, flushed as it goes), overlay.mp4 for videos, cameras and bags, "
        "and for a ROS bag a new bag with the detections on /clvit/mask, /clvit/overlay, /clvit/line "
        "and /clvit/navigation. Outputs keep each frame's resolution.",
        epilog="examples: clvit detect dive.mp4 --weights best.safetensors --out det/ ; "
        "clvit detect run.bag --topic /camera/image_raw --weights model.onnx --out det/",
    )
    d.add_argument("input", metavar="INPUT",
                   help="image, folder of images, video file, camera index (e.g. 0), ROS 1 .bag or ROS 2 bag folder")
    d.add_argument("--weights", required=True, help="checkpoint (.safetensors) or exported model (.onnx)")
    d.add_argument("--out", required=True, metavar="DIR", help="output folder")
    d.add_argument("--runtime", choices=("torch", "onnx"), default=None,
                   help="torch or onnx (default: onnx for a .onnx file, else torch); onnx with a "
                   ".safetensors checkpoint exports it to a temporary ONNX file first")
    d.add_argument("--topic", help="image topic of a bag (sensor_msgs/Image or CompressedImage); "
                   "needed when the bag has several")
    d.add_argument("--every", type=_positive_int, default=1, metavar="K", help="process every K-th frame (default 1)")
    d.add_argument("--max-frames", type=_positive_int, metavar="N", help="stop after N processed frames (e.g. for a camera)")
    d.add_argument("--threads", type=_positive_int, help="CPU threads for the model")
    d.add_argument("--no-spin", action="store_true",
                   help="onnx runtime: idle worker threads sleep instead of spinning (faster when other "
                   "processes share the CPU, slower when the model has it to itself)")
    d.add_argument("--no-frame-images", action="store_true",
                   help="skip masks/ and overlays/ (lines.jsonl, the video and the bag are still written)")
    d.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier run in DIR (without it, such a DIR is refused)")
    d.add_argument("--json", action="store_true", help="print a JSON summary on stdout when done")
    _add_param_flag(d)
    d.set_defaults(handler=run_detect)

    e = sub.add_parser(
        "export", help="export a checkpoint to ONNX (for ONNX Runtime or TensorRT)",
        description="Write an ONNX model that onnx.checker accepts, with the checkpoint's metadata "
        "(model, input size, normalisation, threshold) inside, so '--weights model.onnx' works on its "
        "own. The export is checked against PyTorch on a random input (max |logit difference|).",
        epilog="example: clvit export --weights best.safetensors --out model.onnx --size 960x540",
    )
    e.add_argument("--weights", required=True, help="checkpoint (.safetensors)")
    e.add_argument("--out", required=True, help="output .onnx file")
    e.add_argument("--size", help="input WxH (default: the size the checkpoint was trained at)")
    e.add_argument("--dynamic", action="store_true",
                   help="free height and width, 64..1920 (torch.export-based exporter, opset >= 18; "
                   "a minute or more to export)")
    e.add_argument("--opset", type=int, help="ONNX opset (default 17, or 18 with --dynamic; 14 is the lowest)")
    e.add_argument("--json", action="store_true", help="print the result as JSON")
    e.set_defaults(handler=run_export)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be 1 or more")
    return value


def _add_param_flag(p) -> None:
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override a post-processing threshold (clvit.lines.LineParams; pixels at 960x540, "
                   "scaled to the mask size), e.g. --param merge_angle_deg=8; repeatable")


def line_params_from_args(pairs: list[str]):
    import dataclasses

    from ..errors import ClvitError
    from ..lines import LineParams

    fields = {f.name: f for f in dataclasses.fields(LineParams)}
    overrides = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or name not in fields:
            raise ClvitError(f"--param {pair!r}: expected NAME=VALUE with NAME one of {', '.join(fields)}")
        kind = type(getattr(LineParams(), name))
        try:
            overrides[name] = kind(value) if kind is not int else int(float(value))
        except ValueError:
            raise ClvitError(f"--param {pair!r}: {value!r} is not a number") from None
    return LineParams(**overrides)


def _mask_paths(paths: list[str]):
    from pathlib import Path

    from ..errors import ClvitError
    from ..io import list_images

    for text in paths:
        path = Path(text)
        if path.is_dir():
            masks = list_images(path)
            if not masks:
                raise ClvitError(f"{path}: no mask images in this folder")
            yield from masks
        elif path.exists():
            yield path
        else:
            raise ClvitError(f"{path}: no such file or folder")


def run_lines(args) -> int:
    from pathlib import Path

    import numpy as np

    from ..detect import draw_overlay
    from ..io import read_grey, read_mask, write_image
    from ..lines import detect_lines

    params = line_params_from_args(args.param)
    if not args.json:
        print(f"{'source':<40}{'angle_deg':>10}{'offset_px':>11}{'votes':>8}{'lines':>7}")
    for path in _mask_paths(args.paths):
        if args.probability:
            mask = read_grey(path).astype(np.float32) / 255.0
        else:
            mask = read_mask(path)
        result = detect_lines(mask, params)
        if args.json:
            print(json.dumps(result.to_dict(source=str(path))), flush=True)
        else:
            d = result.dominant
            cells = (f"{d.angle_deg:>10.2f}{d.offset_px:>11.1f}{round(d.votes):>8d}" if d
                     else f"{'-':>10}{'-':>11}{'-':>8}")
            print(f"{str(path):<40}{cells}{len(result.lines):>7d}", flush=True)
        if args.draw:
            binary = (mask > params.probability_threshold if args.probability else mask > 0).astype(np.uint8)
            picture = np.dstack([binary * 90] * 3).astype(np.uint8)
            write_image(Path(args.draw) / f"{path.stem}.png", draw_overlay(picture, binary, result))
    return 0


def run_detect(args) -> int:
    from pathlib import Path

    from ..detect import run_detection
    from ..inference import Predictor

    runtime = args.runtime or ("onnx" if Path(args.weights).suffix == ".onnx" else "torch")
    with tempfile.TemporaryDirectory(prefix="clvit-detect-") as tmp:
        weights = args.weights
        if runtime == "onnx" and Path(weights).suffix != ".onnx":  # a checkpoint: export it first
            from ..checkpoint import load_model
            from ..export import export_onnx

            model, meta = load_model(weights)
            weights = export_onnx(model, Path(tmp) / "model.onnx", size=(meta.width, meta.height), meta=meta)
        predictor = Predictor.from_weights(weights, runtime=runtime, threads=args.threads, spin=not args.no_spin)
    summary = run_detection(args.input, predictor, args.out, topic=args.topic, every=args.every,
                            max_frames=args.max_frames, line_params=line_params_from_args(args.param),
                            save_images=not args.no_frame_images, progress=True, overwrite=args.overwrite)
    if args.json:
        print(json.dumps(summary.to_dict(), indent=2))
    else:
        extra = "".join(f", {what} {path}" for what, path in (("video", summary.overlay_video), ("bag", summary.bag)) if path)
        if summary.skipped_files:
            extra += f"; {len(summary.skipped_files)} unreadable files skipped (named in the warnings above)"
        print(f"{summary.frames} frames ({summary.frames_with_line} with a line), mean model latency "
              f"{summary.mean_latency_ms} ms: {summary.lines_jsonl}{extra}")
    return 0


def run_export(args) -> int:
    from pathlib import Path

    from ..checkpoint import load_model
    from ..export import export_onnx, load_onnx, parity_max_abs_diff
    from ..io import parse_size

    model, meta = load_model(args.weights)
    size = parse_size(args.size) if args.size else (meta.width, meta.height)
    path = export_onnx(model, args.out, size=size, dynamic=args.dynamic, meta=meta, opset=args.opset)
    runner = load_onnx(path)
    max_abs_diff = parity_max_abs_diff(model, runner, size)
    result = {"onnx": str(path), "model": meta.model, "width": size[0], "height": size[1],
              "dynamic": args.dynamic, "opset": runner.meta.extra["onnx"]["opset"],
              "size_mb": round(Path(path).stat().st_size / 1e6, 2), "max_abs_diff": max_abs_diff}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"wrote {path} ({result['size_mb']} MB, {meta.model} at {size[0]}x{size[1]}"
              f"{', dynamic' if args.dynamic else ''}, opset {result['opset']}); "
              f"max |logit difference| vs PyTorch: {max_abs_diff:.2e}")
    return 0
