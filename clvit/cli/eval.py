"""`clvit eval`: caveline metrics of a checkpoint on dataset sites."""

from __future__ import annotations

from ._common import add_runtime_arguments, comma_list, positive_int, report


def add_command(sub) -> None:
    e = sub.add_parser(
        "eval",
        help="caveline IoU / F1 / tolerance-F1 of a checkpoint on dataset sites",
        description="Metrics for the caveline class at each image's own resolution: IoU, precision, "
        "recall and F1 over all pixels of a site, mean per-image IoU, and F1 with a 2 px tolerance.",
    )
    e.add_argument("--weights", required=True, help="checkpoint (.safetensors), exported .onnx or OpenVINO .xml")
    e.add_argument("--data", required=True, help="dataset root")
    e.add_argument(
        "--sites", type=comma_list("site", "mexico"), required=True, help="comma-separated sites, e.g. mexico"
    )
    add_runtime_arguments(e)
    e.add_argument("--threads", type=positive_int, help="CPU threads for the model")
    e.add_argument("--json", action="store_true", help="print the metrics as JSON")
    e.set_defaults(handler=run_eval)


def run_eval(args) -> int:
    from ..evaluate import evaluate

    result = evaluate(
        args.weights, args.data, args.sites, runtime=args.runtime, threads=args.threads, precision=args.precision
    )
    lines = [
        f"{result['model']} at {result['width']}x{result['height']} ({result['runtime']} {result['precision']})",
        f"{'site':<12}{'images':>7}{'IoU':>8}{'P':>8}{'R':>8}{'F1':>8}{'mIoU':>8}{'tolF1':>8}",
    ]
    rows = list(result["sites"].items()) + ([("all", result["all"])] if "all" in result else [])
    for site, m in rows:
        lines.append(
            f"{site:<12}{m['images']:>7}{m['iou']:>8.3f}{m['precision']:>8.3f}{m['recall']:>8.3f}"
            f"{m['f1']:>8.3f}{m['mean_iou']:>8.3f}{m['tolerance_f1']:>8.3f}"
        )
    report(args, result, "\n".join(lines))
    return 0
