"""`clvit lines`, `clvit detect` and `clvit export`."""

from __future__ import annotations

import argparse
import json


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
        "and for a ROS bag a new bag with the detections on the topics of docs/ros.md (under --ns, by default "
        "clvit next to the image topic: /camera/clvit/mask, ...). Outputs keep each frame's resolution.",
        epilog="examples: clvit detect dive.mp4 --weights best.safetensors --out det/ ; "
        "clvit detect run.bag --topic /camera/image_raw --weights model.onnx --out det/",
    )
    d.add_argument("input", metavar="INPUT",
                   help="image, folder of images, video file, camera index (e.g. 0), ROS 1 .bag or ROS 2 bag folder")
    d.add_argument("--weights", required=True, help="checkpoint (.safetensors), exported model (.onnx) or OpenVINO IR (.xml)")
    d.add_argument("--out", required=True, metavar="DIR", help="output folder")
    d.add_argument("--runtime", choices=("torch", "onnx", "openvino"), default=None,
                   help="torch, onnx (ONNX Runtime) or openvino (default: the one the weights file is for: "
                   ".onnx -> onnx, .xml -> openvino, else torch); onnx/openvino with a .safetensors "
                   "checkpoint export it in memory first")
    d.add_argument("--precision", choices=("auto", "fp32", "bf16", "int8"), default="auto",
                   help="openvino: auto (int8 for a quantised IR, else bf16 where the CPU has it, else fp32), "
                   "fp32, bf16, or int8 (a quantised IR from 'clvit export --int8')")
    d.add_argument("--topic", help="image topic of a bag (sensor_msgs/Image or CompressedImage); "
                   "needed when the bag has several")
    d.add_argument("--ns", help="ROS namespace of a bag's detection topics (default: clvit next to the image topic)")
    d.add_argument("--every", type=_positive_int, default=1, metavar="K", help="process every K-th frame (default 1)")
    d.add_argument("--max-frames", type=_positive_int, metavar="N", help="stop after N processed frames (e.g. for a camera)")
    d.add_argument("--threads", type=_positive_int, help="CPU threads for the model")
    d.add_argument("--no-spin", action="store_true",
                   help="onnx runtime: idle worker threads sleep instead of spinning (faster when other "
                   "processes share the CPU, slower when the model has it to itself)")
    d.add_argument("--no-frame-images", action="store_true",
                   help="skip masks/ and overlays/ (lines.jsonl, the video and the bag are still written)")
    d.add_argument("--json", action="store_true", help="print a JSON summary on stdout when done")
    _add_param_flag(d)
    d.set_defaults(handler=run_detect)

    e = sub.add_parser(
        "export", help="export a checkpoint to ONNX (ONNX Runtime, TensorRT) or an OpenVINO IR (fp32 / int8)",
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
    e.add_argument("--format", choices=("onnx", "openvino"), default=None,
                   help="onnx (default) or openvino (an IR, OUT.xml + OUT.bin, for --runtime openvino); "
                   "default: from the suffix of --out")
    e.add_argument("--int8", action="store_true",
                   help="openvino: quantise to int8 (NNCF post-training quantisation) calibrated on --calibrate")
    e.add_argument("--calibrate", metavar="DIR", help="with --int8: your own frames (a folder, or ROOT/<site>/images)")
    e.add_argument("--calibration-frames", type=int, default=100, metavar="N",
                   help="with --int8: frames to calibrate on, spread over DIR (default %(default)s, at most 300)")
    e.add_argument("--check-data", metavar="ROOT", help="with --int8: labelled dataset to check accuracy on")
    e.add_argument("--check-sites", metavar="A,B", help="with --int8: held-out sites of --check-data")
    e.add_argument("--max-iou-drop", type=float, default=1.0, metavar="POINTS",
                   help="with --int8: refuse (write nothing) when int8 IoU falls more than this many "
                   "points below fp32 on the check sites (default %(default)s)")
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

    import cv2
    import numpy as np

    from ..detect import draw_overlay
    from ..errors import ClvitError
    from ..io import read_mask, write_image
    from ..lines import detect_lines

    params = line_params_from_args(args.param)
    if not args.json:
        print(f"{'source':<40}{'angle_deg':>10}{'offset_px':>11}{'votes':>8}{'lines':>7}")
    for path in _mask_paths(args.paths):
        if args.probability:
            grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if grey is None:
                raise ClvitError(f"{path}: not a readable mask image (corrupt, truncated or unknown format)")
            mask = grey.astype(np.float32) / 255.0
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

    predictor = Predictor.from_weights(args.weights, runtime=args.runtime, threads=args.threads,
                                       spin=not args.no_spin, precision=args.precision)
    summary = run_detection(args.input, predictor, args.out, topic=args.topic, every=args.every,
                            max_frames=args.max_frames, line_params=line_params_from_args(args.param),
                            save_images=not args.no_frame_images, progress=True, namespace=args.ns)
    if args.json:
        print(json.dumps(summary.to_dict(), indent=2))
    else:
        extra = "".join(f", {what} {path}" for what, path in (("video", summary.overlay_video), ("bag", summary.bag)) if path)
        print(f"{summary.frames} frames ({summary.frames_with_line} with a line), mean model latency "
              f"{summary.mean_latency_ms} ms: {summary.lines_jsonl}{extra}")
    return 0


def run_export(args) -> int:
    from pathlib import Path

    from ..checkpoint import load_model
    from ..errors import ClvitError
    from ..export import export_onnx, load_onnx, parity_max_abs_diff
    from ..io import parse_size

    fmt = args.format or ("openvino" if Path(args.out).suffix == ".xml" else "onnx")
    if fmt == "openvino":
        return _run_export_openvino(args)
    if args.int8:
        raise ClvitError("--int8 is for --format openvino")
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


def _run_export_openvino(args) -> int:
    from pathlib import Path

    from ..checkpoint import load_model
    from ..errors import ClvitError
    from ..export import parity_max_abs_diff
    from ..io import parse_size
    from ..openvino_ir import export_int8_checked, export_openvino, load_openvino

    out = Path(args.out)
    if out.suffix != ".xml":
        raise ClvitError(f"{out}: an OpenVINO IR is written as NAME.xml (+ NAME.bin beside it)")
    if args.dynamic:
        raise ClvitError("--dynamic is for --format onnx")
    size = parse_size(args.size) if args.size else None
    result = {"openvino": str(out), "precision": "int8" if args.int8 else "fp32"}
    if args.int8:
        if not args.calibrate:
            raise ClvitError("--int8 needs --calibrate DIR: frames of your own footage to calibrate on")
        if bool(args.check_data) != bool(args.check_sites):
            raise ClvitError("--check-data and --check-sites go together")
        sites = [s for s in (args.check_sites or "").split(",") if s]
        result.update(export_int8_checked(args.weights, out, size, args.calibrate, args.check_data, sites,
                                          frames=args.calibration_frames, max_iou_drop=args.max_iou_drop / 100))
        model, meta = load_model(args.weights)
    else:
        model, meta = load_model(args.weights)
        export_openvino(model, out, size or (meta.width, meta.height), meta)
        result["max_abs_diff"] = parity_max_abs_diff(model, load_openvino(out, precision="fp32"),
                                                     size or (meta.width, meta.height))
    runner_meta = load_openvino(out, precision="fp32").meta
    result.update(model=meta.model, width=runner_meta.width, height=runner_meta.height,
                  size_mb=round((out.stat().st_size + out.with_suffix(".bin").stat().st_size) / 1e6, 2))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        checked = (f"; IoU on {args.check_sites}: fp32 {result['fp32_iou']}, int8 {result['int8_iou']}"
                   if result.get("int8_iou") is not None else "")
        diff = f"; max |logit difference| vs PyTorch: {result['max_abs_diff']:.2e}" if "max_abs_diff" in result else ""
        unchecked = "; accuracy NOT checked (give --check-data/--check-sites)" if args.int8 and not checked else ""
        print(f"wrote {out} + {out.with_suffix('.bin').name} ({result['size_mb']} MB, {meta.model} "
              f"{result['precision']} at {result['width']}x{result['height']}){checked}{diff}{unchecked}")
    return 0
