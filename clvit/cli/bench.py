"""`clvit bench`: the paper's Table II on this machine (speed, size, FLOPs, memory)."""

from __future__ import annotations

from ._common import comma_list, report, size_arg


def add_command(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="measure parameters, size, GFLOPs, latency, FPS and memory of models side by side",
        description="Time each model at batch 1 in this one process, like the paper's Table II. "
        "deeplabv3plus is always measured too: every FPS is also given as a ratio to it, since "
        "absolute figures on a shared machine drift and ratios do not. Weights are random "
        "(speed does not depend on them).",
        epilog="Example: clvit bench --models clvit-light,unet --size 960x540 --threads 2 --json",
    )
    # Default resolved in the handler: importing clvit.bench pulls in torch.
    p.add_argument(
        "--models",
        type=comma_list("model", "clvit-light,unet"),
        default=None,
        help="comma-separated registry names (see 'clvit models'); default: the paper's "
        "Table II models clvit-light,clvit-base,unet,dpt,deeplabv3plus,pan,emanet",
    )
    p.add_argument(
        "--size",
        type=size_arg,
        default="960x540",
        metavar="WxH",
        help="input WIDTHxHEIGHT in px (default: %(default)s, the paper's)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="CPU threads for torch / onnxruntime (default: torch's default, all cores)",
    )
    p.add_argument(
        "--runtime",
        type=comma_list("runtime", "torch,onnx"),
        default="torch",
        metavar="R[,R]",
        help="torch (eager, inference mode), onnx (ONNX Runtime CPU), openvino, a comma list, or "
        "all (default: %(default)s); onnx/openvino export to a temporary file first",
    )
    p.add_argument(
        "--precision",
        type=comma_list("precision", "fp32,bf16"),
        default="fp32",
        metavar="P[,P]",
        help="fp32, bf16, int8 (openvino only; int8 calibrated on random frames: speed only), a comma "
        "list, or all (default: %(default)s). Every model is timed in every runtime x precision, "
        "and 'best x' compares each model's fastest configuration with deeplabv3plus's fastest",
    )
    p.add_argument(
        "--no-spin",
        action="store_true",
        help="onnx runtime: idle worker threads sleep instead of spinning (use on a busy machine)",
    )
    p.add_argument("--warmup", type=int, default=2, help="untimed forwards per model first (default: %(default)s)")
    p.add_argument("--runs", type=int, default=20, help="timed forwards per model (default: %(default)s)")
    p.add_argument(
        "--max-seconds",
        type=float,
        default=None,
        help="stop a model's timed runs after this many seconds (at least 3 runs); "
        "keeps slow models (dpt, emanet) affordable",
    )
    p.add_argument("--json", action="store_true", help="print a JSON list (one object per model) instead of the table")
    p.add_argument(
        "--save",
        metavar="FILE.json",
        default=None,
        help="also write the JSON list to this file (e.g. to keep next to BENCHMARKS.md)",
    )
    p.set_defaults(handler=run_bench_command)


def run_bench_command(args) -> int:
    from ..bench import DEFAULT_MODELS, PRECISIONS, RUNTIMES, BenchConfig, format_table, run_bench
    from ..io import write_json

    width, height = args.size
    models = args.models or list(DEFAULT_MODELS)
    runtimes = list(RUNTIMES) if args.runtime == ["all"] else args.runtime
    precisions = list(PRECISIONS) if args.precision == ["all"] else args.precision
    cfg = BenchConfig(
        models=models,
        width=width,
        height=height,
        threads=args.threads,
        runtimes=runtimes,
        precisions=precisions,
        warmup=args.warmup,
        runs=args.runs,
        max_seconds=args.max_seconds,
        spin=not args.no_spin,
    )
    rows = run_bench(cfg)
    if args.save:
        write_json(args.save, rows)
    report(args, rows, format_table(rows))
    return 0
