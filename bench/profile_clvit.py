"""Where a model's time goes: a profiler over a few batch-1 forwards, summed by module.

    .venv/bin/python bench/profile_clvit.py --model clvit-light-paper --size 960x540 --threads 2
    .venv/bin/python bench/profile_clvit.py --model clvit-light --threads 2 --runtime onnx

PyTorch (default): the share of wall time per top-level block (encoder, decoder stages, refiner
parts, head/upsample) by forward hooks, and the slowest operators by torch.profiler.
ONNX Runtime: the model as `clvit bench --runtime onnx` runs it, with ONNX Runtime's own profiler:
kernel time per part (encoder, decoder, the rest, and the layout reorders of its blocked NCHWc
format) and the slowest nodes. The profiler's overhead makes the sums exceed the wall time.
Weights are random: speed does not depend on them.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import torch


def timed_modules(model: torch.nn.Module, x: torch.Tensor, depth: int) -> list[tuple[str, torch.nn.Module]]:
    """Modules `depth` levels down and leaves above that level, so that no time is counted twice.
    Containers that are never called themselves (module lists, a Sequential its owner iterates
    over) do not count as a level: their items stand in."""
    called = set()
    handles = [m.register_forward_pre_hook(lambda m, a: called.add(id(m))) for m in model.modules()]
    with torch.inference_mode():
        model(x)
    for h in handles:
        h.remove()
    picked = []

    def visit(name: str, module: torch.nn.Module, level: int) -> None:
        children = list(module.named_children())
        if id(module) in called and (level == depth or not children):
            picked.append((name, module))
            return
        for child_name, child in children:
            visit(f"{name}.{child_name}" if name else child_name, child, level + (id(child) in called))

    visit("", model, 0)
    return picked


def module_times_ms(model: torch.nn.Module, x: torch.Tensor, runs: int, depth: int) -> dict[str, float]:
    """Mean wall time per module (see `timed_modules`) by forward pre/post hooks, and the total."""
    spans: dict[str, float] = defaultdict(float)
    starts: dict[str, float] = {}
    handles = []
    for name, module in timed_modules(model, x, depth):
        handles.append(
            module.register_forward_pre_hook(lambda m, a, n=name: starts.__setitem__(n, time.perf_counter()))
        )
        handles.append(
            module.register_forward_hook(
                lambda m, a, o, n=name: spans.__setitem__(n, spans[n] + time.perf_counter() - starts[n])
            )
        )
    with torch.inference_mode():
        model(x)
        spans.clear()
        t0 = time.perf_counter()
        for _ in range(runs):
            model(x)
        total = time.perf_counter() - t0
    for h in handles:
        h.remove()
    out = {k: v / runs * 1000 for k, v in spans.items()}
    out["(total forward)"] = total / runs * 1000
    return out


def onnx_profile(model: torch.nn.Module, size: tuple[int, int], threads: int, runs: int, top: int) -> None:
    """Per-node kernel times from ONNX Runtime's profiler, summed by part of the model."""
    import json
    import tempfile
    from pathlib import Path

    import numpy as np
    import onnxruntime as ort

    from clvit.export import export_onnx, session_options

    width, height = size
    x = np.random.default_rng(0).standard_normal((1, 3, height, width), dtype=np.float32)
    with tempfile.TemporaryDirectory(prefix="clvit-profile-") as tmp:
        path = export_onnx(model, Path(tmp) / "model.onnx", size=size)
        session = ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])
        session.run(None, {"image": x})
        t0 = time.perf_counter()
        for _ in range(runs):
            session.run(None, {"image": x})
        wall_ms = (time.perf_counter() - t0) / runs * 1000
        options = session_options(threads)
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tmp) / "profile")
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        for _ in range(runs + 1):
            session.run(None, {"image": x})
        events = json.loads(Path(session.end_profiling()).read_text())
    nodes = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    nodes = nodes[len(nodes) // (runs + 1) :]  # the first run warms up
    by_part: dict[str, float] = defaultdict(float)
    by_node: dict[tuple[str, str], float] = defaultdict(float)
    for e in nodes:
        name, op = e["name"][: -len("_kernel_time")], e["args"]["op_name"]
        part = name.strip("/").split("/")[0]
        part = (
            part
            if part in ("encoder", "decoder")
            else "layout reorders"
            if op.startswith("Reorder")
            else "rest (refiner, head, glue)"
        )
        by_part[part] += e["dur"] / 1000 / runs
        by_node[(name, op)] += e["dur"] / 1000 / runs
    print(
        f"ONNX Runtime, {width}x{height}, {threads} threads: {wall_ms:.1f} ms per run unprofiled, "
        f"{sum(by_part.values()):.1f} ms of kernel time profiled"
    )
    for part, ms in sorted(by_part.items(), key=lambda kv: -kv[1]):
        print(f"  {part:<40}{ms:9.1f} ms")
    print("slowest nodes:")
    for (name, op), ms in sorted(by_node.items(), key=lambda kv: -kv[1])[:top]:
        print(f"  {name[:70]:<72}{op:<20}{ms:7.2f} ms")


def main() -> None:
    from clvit.io import parse_size
    from clvit.models import create_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="clvit-light-paper")
    ap.add_argument("--size", default="960x540", help="WIDTHxHEIGHT px")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--depth", type=int, default=2, help="module depth to sum over (1: encoder/decoder/refiner/head)")
    ap.add_argument("--ops", type=int, default=15, help="show this many slowest operators")
    ap.add_argument("--runtime", choices=("torch", "onnx"), default="torch")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    width, height = parse_size(args.size)
    model = create_model(args.model).eval()
    if args.runtime == "onnx":
        onnx_profile(model, (width, height), args.threads, max(args.runs, 5), args.ops)
        return
    x = torch.randn(1, 3, height, width)

    times = module_times_ms(model, x, args.runs, args.depth)
    total = times.pop("(total forward)")
    print(f"{args.model} {width}x{height}, {args.threads} threads: {total:.1f} ms per forward ({1000 / total:.2f} FPS)")
    for name, ms in sorted(times.items(), key=lambda kv: -kv[1]):
        print(f"  {name:<40}{ms:9.1f} ms {100 * ms / total:6.1f} %")
    print(f"  {'(rest: functional glue, e.g. upsampling)':<40}{total - sum(times.values()):9.1f} ms")

    from torch.profiler import ProfilerActivity, profile

    with torch.inference_mode(), profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(args.runs):
            model(x)
    print(
        prof.key_averages(group_by_input_shape=True).table(
            sort_by="self_cpu_time_total", row_limit=args.ops, max_name_column_width=28, max_shapes_column_width=60
        )
    )


if __name__ == "__main__":
    main()
