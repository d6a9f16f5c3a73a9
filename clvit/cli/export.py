"""`clvit export`: a checkpoint -> ONNX (for ONNX Runtime or TensorRT)."""

from __future__ import annotations

from ._common import positive_int, report, size_arg


def add_command(sub) -> None:
    e = sub.add_parser(
        "export", help="export a checkpoint to ONNX (for ONNX Runtime or TensorRT)",
        description="Write an ONNX model that onnx.checker accepts, with the checkpoint's metadata "
        "(model, input size, normalisation, threshold) inside, so '--weights model.onnx' works on its "
        "own. The export is checked against PyTorch on a random input (max |logit difference|).",
        epilog="example: clvit export --weights best.safetensors --out model.onnx --size 960x540",
    )
    e.add_argument("--weights", required=True, help="checkpoint (.safetensors)")
    e.add_argument("--out", required=True, help="output .onnx file")
    e.add_argument("--size", type=size_arg, metavar="WxH", help="input WxH (default: the size the checkpoint was trained at)")
    e.add_argument("--dynamic", action="store_true",
                   help="free height and width, 64..1920 (torch.export-based exporter, opset >= 18; "
                   "a minute or more to export)")
    e.add_argument("--opset", type=positive_int, help="ONNX opset (default 17, or 18 with --dynamic; 14 is the lowest)")
    e.add_argument("--json", action="store_true", help="print the result as JSON")
    e.set_defaults(handler=run_export)


def run_export(args) -> int:
    from pathlib import Path

    from ..checkpoint import load_model
    from ..export import export_onnx, load_onnx, parity_max_abs_diff

    model, meta = load_model(args.weights)
    size = args.size or (meta.width, meta.height)
    path = export_onnx(model, args.out, size=size, dynamic=args.dynamic, meta=meta, opset=args.opset)
    runner = load_onnx(path)
    max_abs_diff = parity_max_abs_diff(model, runner, size)
    result = {"onnx": str(path), "model": meta.model, "width": size[0], "height": size[1],
              "dynamic": args.dynamic, "opset": runner.meta.extra["onnx"]["opset"],
              "size_mb": round(Path(path).stat().st_size / 1e6, 2), "max_abs_diff": max_abs_diff}
    report(args, result, f"wrote {path} ({result['size_mb']} MB, {meta.model} at {size[0]}x{size[1]}"
           f"{', dynamic' if args.dynamic else ''}, opset {result['opset']}); "
           f"max |logit difference| vs PyTorch: {max_abs_diff:.2e}")
    return 0
