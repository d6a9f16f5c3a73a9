"""`clvit export`: a checkpoint -> ONNX (ONNX Runtime, TensorRT) or an OpenVINO IR (fp32 / int8)."""

from __future__ import annotations

from ..train.qat import QatParams
from ._common import comma_list, positive_int, positive_number, report, size_arg


def add_command(sub) -> None:
    e = sub.add_parser(
        "export",
        help="export a checkpoint to ONNX (ONNX Runtime, TensorRT) or an OpenVINO IR (fp32 / int8)",
        description="Write an ONNX model that onnx.checker accepts, with the checkpoint's metadata "
        "(model, input size, normalisation, threshold) inside, so '--weights model.onnx' works on its "
        "own; with --out NAME.xml an OpenVINO IR instead (fp32, or int8 with --int8). The export is "
        "checked against PyTorch on a random input (max |logit difference|).",
        epilog="example: clvit export --weights best.safetensors --out model.onnx --size 960x540",
    )
    e.add_argument(
        "--weights",
        help="checkpoint (.safetensors) (default: the shipped one, trained at 640x360; docs/model-card.md "
        "measures it at the faster --size 480x270)",
    )
    e.add_argument("--out", required=True, help="output NAME.onnx, or NAME.xml for an OpenVINO IR")
    e.add_argument(
        "--size", type=size_arg, metavar="WxH", help="input WxH (default: the size the checkpoint was trained at)"
    )
    e.add_argument(
        "--dynamic",
        action="store_true",
        help="free height and width, 64..1920 (torch.export-based exporter, opset >= 18; a minute or more to export)",
    )
    e.add_argument("--opset", type=positive_int, help="ONNX opset (default 17, or 18 with --dynamic; 14 is the lowest)")
    e.add_argument(
        "--format",
        choices=("onnx", "openvino"),
        default=None,
        help="onnx or openvino (an IR, OUT.xml + OUT.bin, for --runtime openvino); default: from the suffix of --out",
    )
    e.add_argument(
        "--int8",
        action="store_true",
        help="openvino: quantise to int8 (NNCF post-training quantisation) calibrated on --calibrate",
    )
    e.add_argument(
        "--qat",
        action="store_true",
        help="with --int8: fine-tune quantisation-aware (NNCF) on the --calibrate frames before the export, "
        "the fp32 model as teacher (no labels needed): where post-training quantisation costs accuracy",
    )
    e.add_argument(
        "--qat-steps",
        type=positive_int,
        default=QatParams.steps,
        metavar="N",
        help=f"with --qat: optimiser steps of {QatParams.batch} frames at the checkpoint's training size "
        "(default %(default)s)",
    )
    e.add_argument(
        "--qat-lr",
        type=positive_number,
        default=QatParams.lr,
        metavar="LR",
        help="with --qat: learning rate (default %(default)s)",
    )
    e.add_argument("--calibrate", metavar="DIR", help="with --int8: your own frames (a folder, or ROOT/<site>/images)")
    e.add_argument(
        "--calibration-frames",
        type=positive_int,
        default=100,
        metavar="N",
        help="with --int8: frames to calibrate on, spread over DIR (default %(default)s, at most 300)",
    )
    e.add_argument("--check-data", metavar="ROOT", help="with --int8: labelled dataset to check accuracy on")
    e.add_argument(
        "--check-sites",
        type=comma_list("site", "mexico"),
        metavar="A,B",
        help="with --int8: held-out sites of --check-data",
    )
    e.add_argument(
        "--max-iou-drop",
        type=float,
        default=1.0,
        metavar="POINTS",
        help="with --int8: refuse (write nothing) when int8 IoU falls more than this many "
        "points below fp32 on the check sites (default %(default)s)",
    )
    e.add_argument("--json", action="store_true", help="print the result as JSON")
    e.set_defaults(handler=run_export)


def run_export(args) -> int:
    from pathlib import Path

    from ..checkpoint import load_model
    from ..errors import ClvitError
    from ..export import export_onnx, load_onnx, parity_max_abs_diff
    from ..shipped import weights_or_shipped

    args.weights = weights_or_shipped(args.weights)
    fmt = args.format or ("openvino" if Path(args.out).suffix == ".xml" else "onnx")
    if fmt == "openvino":
        return _run_export_openvino(args)
    if args.int8:
        raise ClvitError("--int8 is for --format openvino")
    if args.qat:
        raise ClvitError("--qat is for --int8 (an OpenVINO IR)")
    if Path(args.out).suffix != ".onnx":  # --weights, detect and eval tell an ONNX model by its suffix
        raise ClvitError(f"{args.out}: an ONNX model is written as NAME.onnx (an OpenVINO IR as NAME.xml)")
    model, meta = load_model(args.weights)
    size = args.size or (meta.width, meta.height)
    path = export_onnx(model, args.out, size=size, dynamic=args.dynamic, meta=meta, opset=args.opset)
    runner = load_onnx(path)
    max_abs_diff = parity_max_abs_diff(model, runner, size)
    result = {
        "onnx": str(path),
        "model": meta.model,
        "width": size[0],
        "height": size[1],
        "dynamic": args.dynamic,
        "opset": runner.meta.extra["onnx"]["opset"],
        "size_mb": round(Path(path).stat().st_size / 1e6, 2),
        "max_abs_diff": max_abs_diff,
    }
    report(
        args,
        result,
        f"wrote {path} ({result['size_mb']} MB, {meta.model} at {size[0]}x{size[1]}"
        f"{', dynamic' if args.dynamic else ''}, opset {result['opset']}); "
        f"max |logit difference| vs PyTorch: {max_abs_diff:.2e}",
    )
    return 0


def _run_export_openvino(args) -> int:
    from pathlib import Path

    from ..checkpoint import load_model
    from ..errors import ClvitError
    from ..export import parity_max_abs_diff
    from ..openvino_ir import export_int8_checked, export_openvino, load_openvino

    out = Path(args.out)
    if out.suffix != ".xml":
        raise ClvitError(f"{out}: an OpenVINO IR is written as NAME.xml (+ NAME.bin beside it)")
    if args.dynamic:
        raise ClvitError("--dynamic is for --format onnx")
    if args.qat and not args.int8:
        raise ClvitError("--qat fine-tunes for int8: give --int8 too")
    size = args.size
    result = {"openvino": str(out), "precision": "int8" if args.int8 else "fp32"}
    if args.int8:
        if not args.calibrate:
            raise ClvitError("--int8 needs --calibrate DIR: frames of your own footage to calibrate on")
        if bool(args.check_data) != bool(args.check_sites):
            raise ClvitError("--check-data and --check-sites go together")
        sites = args.check_sites or []
        result.update(
            export_int8_checked(
                args.weights,
                out,
                size,
                args.calibrate,
                args.check_data,
                sites,
                frames=args.calibration_frames,
                max_iou_drop=args.max_iou_drop / 100,
                qat=QatParams(steps=args.qat_steps, lr=args.qat_lr) if args.qat else None,
                log=_log_qat_step,
            )
        )
        model, meta = load_model(args.weights)
    else:
        model, meta = load_model(args.weights)
        export_openvino(model, out, size or (meta.width, meta.height), meta)
        result["max_abs_diff"] = parity_max_abs_diff(
            model, load_openvino(out, precision="fp32"), size or (meta.width, meta.height)
        )
    runner_meta = load_openvino(out, precision="fp32").meta
    result.update(
        model=meta.model,
        width=runner_meta.width,
        height=runner_meta.height,
        size_mb=round((out.stat().st_size + out.with_suffix(".bin").stat().st_size) / 1e6, 2),
    )
    checked = (
        f"; IoU on {','.join(args.check_sites)}: fp32 {result['fp32_iou']}, int8 {result['int8_iou']}"
        if result.get("int8_iou") is not None
        else ""
    )
    diff = f"; max |logit difference| vs PyTorch: {result['max_abs_diff']:.2e}" if "max_abs_diff" in result else ""
    unchecked = "; accuracy NOT checked (give --check-data/--check-sites)" if args.int8 and not checked else ""
    report(
        args,
        result,
        f"wrote {out} + {out.with_suffix('.bin').name} ({result['size_mb']} MB, {meta.model} "
        f"{result['precision']}{' (qat)' if args.qat else ''} at {result['width']}x{result['height']})"
        f"{checked}{diff}{unchecked}",
    )
    return 0


def _log_qat_step(step: int, loss: float) -> None:
    import sys

    print(f"qat step {step}: distillation loss {loss:.4f}", file=sys.stderr)
