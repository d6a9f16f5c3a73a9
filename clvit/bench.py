"""Inference speed side by side, like the paper's Table II: parameters, fp32 size, GFLOPs,
latency, FPS at batch 1 and peak memory, for any registered models, in one process.

    >>> from clvit.bench import BenchConfig, run_bench, format_table
    >>> rows = run_bench(BenchConfig(models=["clvit-light"], width=128, height=64, runs=2))
    >>> [r["model"] for r in rows]
    ['deeplabv3plus', 'clvit-light']

Absolute figures drift on a shared machine; the FPS ratio to DeepLabv3+ measured in the same
run does not (much), so `deeplabv3plus` is always measured too and every row carries its ratio.

Each model runs in every requested runtime and precision (torch and onnx: fp32; openvino: fp32,
bf16 and int8 where the CPU has them). Two ratios answer two questions:
- `fps_ratio_vs_deeplabv3plus`: against DeepLabv3+ in the same runtime and precision;
- `best_fps_ratio_vs_deeplabv3plus`: each model's fastest configuration against DeepLabv3+'s
  fastest ("best vs best", what a user choosing a runtime for each model gets). Speed does not
  depend on weights, so rows use random weights and int8 is calibrated on random frames;
  whether a precision keeps accuracy is a separate measurement on a trained checkpoint
  (`clvit eval --runtime openvino --precision ...`, `clvit export --int8 --check-data`).

Conventions:
- GFLOPs: torch.utils.flop_counter.FlopCounterMode over one forward, i.e. 2 x multiply-adds of
  the convolutions and matrix products (element-wise ops, norms and activations not counted).
- size_mb: parameters x 4 bytes / 1e6 (the paper's "MB" column).
- cpu_ms_median: process CPU time per forward, all threads together. On a shared machine the
  wall clock also counts waiting for other people's work; CPU time mostly does not.
- peak_mem_mb: growth of the process's peak resident memory (VmHWM, reset through
  /proc/self/clear_refs) from just before the model is loaded into the runtime until its last
  timed run, in 1e6 bytes: weights + activations + runtime workspace. Linux only (else None).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .errors import ClvitError

REFERENCE = "deeplabv3plus"
RUNTIMES = ("torch", "onnx", "openvino")
PRECISIONS = ("fp32", "bf16", "int8")
# Paper Table II, FPS on a Core i9-12900 CPU at 960x540.
PAPER_CPU_FPS = {"unet": 2.34, "dpt": 0.46, "deeplabv3plus": 2.41, "clvit-light": 20.21, "clvit-base": 0.77}
DEFAULT_MODELS = ["clvit-light", "clvit-base", "unet", "dpt", "deeplabv3plus", "pan", "emanet"]


@dataclass
class BenchConfig:
    models: list[str] = field(default_factory=lambda: list(DEFAULT_MODELS))
    width: int = 960
    height: int = 540
    threads: int | None = None  # None: torch's default (all cores)
    runtimes: list[str] = field(default_factory=lambda: ["torch"])  # torch, onnx, openvino
    precisions: list[str] = field(default_factory=lambda: ["fp32"])  # fp32, bf16, int8 (openvino)
    warmup: int = 2  # untimed forwards first (allocator, caches, lazy init)
    runs: int = 20  # timed forwards
    max_seconds: float | None = None  # stop a model's timed runs after this long (at least 3 runs)
    spin: bool = True  # onnx: idle worker threads spin (clvit.export.session_options)


def run_bench(cfg: BenchConfig, progress: bool = True) -> list[dict]:
    """Measure every model of `cfg` (plus the reference) and return one dict per model."""
    from .models import list_models

    known = list_models()
    for name in cfg.models:
        if name not in known:
            raise ClvitError(f"unknown model {name!r}; choose from: {', '.join(known)}")
    combos = configurations(cfg.runtimes, cfg.precisions)
    if cfg.threads is not None and cfg.threads < 1:
        raise ClvitError(f"threads {cfg.threads}: must be at least 1")
    if cfg.runs < 1 or cfg.warmup < 0:
        raise ClvitError(f"runs {cfg.runs}, warmup {cfg.warmup}: need runs >= 1 and warmup >= 0")
    if any(runtime == "onnx" for runtime, _ in combos):
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            raise ClvitError("runtime onnx needs the onnxruntime package (pip install onnxruntime)") from None

    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    threads = torch.get_num_threads()
    names = list(dict.fromkeys(cfg.models))
    if REFERENCE not in names:
        names.insert(0, REFERENCE)

    _prime_libraries()
    rows = []
    for name in names:
        for runtime, precision in combos:
            row = bench_model(name, cfg, threads, progress, runtime, precision)
            row["requested"] = name in cfg.models
            rows.append(row)
            _release_memory()

    reference = {(r["runtime"], r["precision"]): r["fps"] for r in rows if r["model"] == REFERENCE}
    best = {}
    for row in rows:
        if row["fps"] > best.get(row["model"], {"fps": 0})["fps"]:
            best[row["model"]] = row
    for row in rows:
        row["fps_ratio_vs_deeplabv3plus"] = round(row["fps"] / reference[row["runtime"], row["precision"]], 3)
        fastest = best[row["model"]]
        row["best_configuration"] = f"{fastest['runtime']} {fastest['precision']}"
        row["best_fps_ratio_vs_deeplabv3plus"] = round(fastest["fps"] / best[REFERENCE]["fps"], 3)
        paper = PAPER_CPU_FPS.get(row["model"])
        row["paper_cpu_fps"] = paper
        row["paper_fps_ratio_vs_deeplabv3plus"] = round(paper / PAPER_CPU_FPS[REFERENCE], 3) if paper else None
    return rows


def configurations(runtimes: list[str], precisions: list[str]) -> list[tuple[str, str]]:
    """(runtime, precision) pairs to measure: torch and onnx run fp32; openvino runs each
    requested precision the CPU supports. An impossible request is an error, not an empty run."""
    from .openvino_ir import cpu_features

    for runtime in runtimes:
        if runtime not in RUNTIMES:
            raise ClvitError(f"runtime {runtime!r}: choose from {', '.join(RUNTIMES)} or all")
    for precision in precisions:
        if precision not in PRECISIONS:
            raise ClvitError(f"precision {precision!r}: choose from {', '.join(PRECISIONS)} or all")
    features = cpu_features() if "openvino" in runtimes else {}
    combos = []
    for runtime in runtimes:
        for precision in precisions:
            if runtime != "openvino" and precision != "fp32":
                continue
            if runtime == "openvino" and precision != "fp32" and not features.get(precision):
                print(
                    f"bench: note: this CPU has no {precision} support, openvino {precision} skipped", file=sys.stderr
                )
                continue
            combos.append((runtime, precision))
    if not combos:
        raise ClvitError(f"nothing to measure: precisions {','.join(precisions)} need --runtime openvino")
    return combos


def bench_model(
    name: str, cfg: BenchConfig, threads: int, progress: bool = True, runtime: str = "torch", precision: str = "fp32"
) -> dict:
    """Build `name` (random weights: speed does not depend on them) and time it at batch 1."""
    from .models import create_model
    from .optimize import optimize_for_cpu

    log = _logger(progress)
    x = torch.randn(1, 3, cfg.height, cfg.width, generator=torch.Generator().manual_seed(0))
    with tempfile.TemporaryDirectory(prefix="clvit-bench-") as tmp:
        if runtime != "torch":
            # Export first, so that the memory figure is the runtime's own (session + weights).
            log(f"{name}: building and exporting to ONNX")
            model = create_model(name).eval()
            params, gflops = _count_params(model), count_flops(model, x) / 1e9
            onnx_path = _export_onnx(model, x, Path(tmp) / "model.onnx", log)
            del model
        _release_memory()
        baseline_mb = _proc_status_mb("VmRSS")
        peak_exact = _reset_peak_memory()
        if runtime == "torch":
            log(f"{name}: building")
            model = create_model(name).eval()
            params = _count_params(model)  # before fusion removes the batch norms' parameters
            # as clvit's Predictor runs it on a CPU; in place, so no copy counts in the memory figure
            model = optimize_for_cpu(model, inplace=True)

            def forward():
                with torch.inference_mode():
                    model(x)
        elif runtime == "onnx":
            session = _onnx_session(onnx_path, threads, cfg.spin)
            input_name, x_np = session.get_inputs()[0].name, x.numpy()

            def forward():
                session.run(None, {input_name: x_np})
        else:
            ov_runner = _openvino_runner(onnx_path, precision, threads, x, log, name)
            x_np = x.numpy()

            def forward():
                ov_runner.run(x_np)

        latencies_ms, cpu_ms = _time_runs(forward, cfg, name, progress)
        peak_mb = _proc_status_mb("VmHWM")
    if runtime == "torch":
        log(f"{name}: counting FLOPs")
        gflops = count_flops(model, x) / 1e9
    median_ms = statistics.median(latencies_ms)
    return {
        "model": name,
        "reference": name == REFERENCE,
        "params": params,
        "size_mb": round(params * 4 / 1e6, 1),
        "gflops": round(gflops, 3),
        "latency_ms_median": round(median_ms, 2),
        "latency_ms_p90": round(float(np.percentile(latencies_ms, 90)), 2),
        "fps": round(1000.0 / median_ms, 3),
        "cpu_ms_median": round(statistics.median(cpu_ms), 2),
        "peak_mem_mb": round(max(peak_mb - baseline_mb, 0.0), 1) if peak_mb and baseline_mb else None,
        "peak_mem_exact": peak_exact,
        "width": cfg.width,
        "height": cfg.height,
        "threads": threads,
        "runtime": runtime,
        "precision": precision,
        "warmup": cfg.warmup,
        "spin": cfg.spin if runtime == "onnx" else None,
        "runs": len(latencies_ms),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_features": features_text(),
    }


def _count_params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def _prime_libraries() -> None:
    """One small forward first, so library imports and one-time kernel set-up (~300 MB) do not
    count as the first model's memory."""
    from .models import create_model

    with torch.inference_mode():
        create_model(REFERENCE).eval()(torch.zeros(1, 3, 64, 64))
    _release_memory()


def count_flops(model: torch.nn.Module, x: torch.Tensor) -> int:
    """FLOPs of one forward (2 x multiply-adds of convs and matmuls), by torch's flop counter."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        model(x)
    return counter.get_total_flops()


def _time_runs(forward, cfg: BenchConfig, name: str, progress: bool) -> tuple[list[float], list[float]]:
    """Wall-clock and process-CPU milliseconds of each timed forward (CPU time: all threads)."""
    from tqdm import tqdm

    bar = {"file": sys.stderr, "leave": False, "disable": None if progress else True}  # None: off unless a tty
    for _ in tqdm(range(cfg.warmup), desc=f"{name} warm-up", **bar):
        forward()
    latencies_ms, cpu_ms = [], []
    started = time.perf_counter()
    min_runs = min(cfg.runs, 3)
    for i in tqdm(range(cfg.runs), desc=f"{name} timed", **bar):
        if cfg.max_seconds is not None and i >= min_runs and time.perf_counter() - started > cfg.max_seconds:
            break
        t0, c0 = time.perf_counter(), time.process_time()
        forward()
        latencies_ms.append((time.perf_counter() - t0) * 1000.0)
        cpu_ms.append((time.process_time() - c0) * 1000.0)
    return latencies_ms, cpu_ms


def _export_onnx(model: torch.nn.Module, x: torch.Tensor, path: Path, log) -> Path:
    """Export at x's size with the toolkit's exporter (what `clvit export` writes)."""
    from .export import export_onnx

    with _quiet_stdout():  # exporters print graphs and progress; --json stdout must stay pure
        try:
            return export_onnx(model, path, size=(x.shape[-1], x.shape[-2]))
        except ClvitError as e:
            # DPT's position-embedding resize (antialiased bicubic) has no TorchScript-exporter
            # symbolic; the torch.export-based exporter handles it at a fixed size.
            log(f"{e}; retrying with the torch.export-based exporter")
            torch.onnx.export(
                model,
                (x,),
                str(path),
                input_names=["image"],
                output_names=["logits"],
                opset_version=18,
                dynamo=True,
                external_data=False,
                verbose=False,
            )
            return path


def _onnx_session(path: Path, threads: int, spin: bool):
    """The session `clvit detect --runtime onnx` runs (clvit.export.session_options)."""
    import onnxruntime as ort

    from .export import session_options

    return ort.InferenceSession(str(path), session_options(threads, spin), providers=["CPUExecutionProvider"])


def _openvino_runner(onnx_path: Path, precision: str, threads: int, x: torch.Tensor, log, name: str):
    """The runner `--runtime openvino --precision P` uses; int8 is quantised on random frames
    (speed only: accuracy needs a trained model and real frames)."""
    from .checkpoint import ModelMeta
    from .openvino_ir import compile_ir, onnx_to_openvino, quantise_int8

    ov_model = onnx_to_openvino(onnx_path)
    meta = ModelMeta(model=name, width=x.shape[-1], height=x.shape[-2])
    if precision == "int8":
        log(f"{name}: quantising to int8 (NNCF, random calibration frames)")
        frames = [torch.randn(x.shape, generator=torch.Generator().manual_seed(i)).numpy() for i in range(4)]
        with _quiet_stdout():
            ov_model = quantise_int8(ov_model, frames)
        meta.extra["openvino"] = {"precision": "int8"}
    return compile_ir(ov_model, meta, onnx_path, precision, threads)


@contextlib.contextmanager
def _quiet_stdout():
    """Send stdout to /dev/null at the file-descriptor level: C++ code writes to fd 1 directly."""
    sys.stdout.flush()
    saved_fd = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            with contextlib.redirect_stdout(devnull):
                yield
        finally:
            os.dup2(saved_fd, 1)
            os.close(saved_fd)


def format_table(rows: list[dict]) -> str:
    """A plain-text table like the paper's Table II, one line per model, plus the conventions."""
    w = max(16, *(len(r["model"]) + 2 for r in rows))
    head = (
        f"{'model':<{w}}{'runtime':<16}{'params M':>9}{'MB':>8}{'GFLOPs':>9}{'median ms':>11}{'p90 ms':>10}"
        f"{'CPU ms':>10}"
        f"{'FPS':>8}{'x DLv3+':>9}{'best x':>8}{'peak MB':>9}{'paper FPS':>11}{'paper x':>9}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        name = r["model"] + ("*" if not r.get("requested", True) else "")
        paper = f"{r['paper_cpu_fps']:.2f}" if r.get("paper_cpu_fps") else "-"
        paper_ratio = (
            f"{r['paper_fps_ratio_vs_deeplabv3plus']:.2f}" if r.get("paper_fps_ratio_vs_deeplabv3plus") else "-"
        )
        peak = f"{r['peak_mem_mb']:.0f}" if r.get("peak_mem_mb") is not None else "-"
        config = f"{r['runtime']} {r['precision']}"
        lines.append(
            f"{name:<{w}}{config:<16}{r['params'] / 1e6:>9.2f}{r['size_mb']:>8.1f}{r['gflops']:>9.1f}"
            f"{r['latency_ms_median']:>11.1f}{r['latency_ms_p90']:>10.1f}{r['cpu_ms_median']:>10.0f}{r['fps']:>8.2f}"
            f"{r['fps_ratio_vs_deeplabv3plus']:>9.2f}{r['best_fps_ratio_vs_deeplabv3plus']:>8.2f}"
            f"{peak:>9}{paper:>11}{paper_ratio:>9}"
        )
    r0 = rows[0]
    runs = ", ".join(f"{r['model']} ({r['runtime']} {r['precision']}) {r['runs']}" for r in rows)
    lines += [
        "",
        f"{r0['width']}x{r0['height']} px, batch 1, {r0['threads']} threads, "
        f"{r0['warmup']} warm-up runs per model; CPU: {r0['cpu']} ({r0['cpu_count']} logical cores; "
        f"{features_text()}).",
        f"Timed runs: {runs}.",
        "x DLv3+: FPS / deeplabv3plus FPS in the same runtime and precision, this run. best x: the",
        "model's fastest configuration / deeplabv3plus's fastest (best vs best). paper: Table II, i9-12900.",
        "GFLOPs = 2 x multiply-adds (convs, matmuls). MB = fp32 parameters. CPU ms = process CPU time",
        "per frame, all threads. peak MB = peak RSS growth while the model is loaded and run.",
    ]
    if any(not r.get("requested", True) for r in rows):
        lines.append("* added as the ratio reference.")
    return "\n".join(lines)


# --- process memory (Linux /proc) -------------------------------------------------------------


def _proc_status_mb(field_name: str) -> float | None:
    """A memory line of /proc/self/status (VmRSS, VmHWM) in 1e6 bytes, None off Linux."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1]) * 1024 / 1e6
    except OSError:
        pass
    return None


def _reset_peak_memory() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where that is not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _release_memory() -> None:
    """Free the last model for real, so the next model's RSS growth is its own: glibc keeps
    freed heap pages mapped unless asked to give them back."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def features_text() -> str:
    """The CPU's matrix features, for a benchmark header: e.g. 'AVX-512 yes, VNNI yes, AMX yes'."""
    from .openvino_ir import cpu_features

    features = cpu_features()
    names = {"avx512": "AVX-512", "vnni": "VNNI", "amx": "AMX", "bf16": "bf16"}
    return ", ".join(f"{label} {'yes' if features.get(key) else 'no'}" for key, label in names.items())


def cpu_model() -> str:
    """The CPU's name as /proc/cpuinfo gives it (platform.processor() elsewhere)."""
    import platform

    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def _logger(enabled: bool):
    def log(message: str) -> None:
        if enabled:
            print(f"bench: {message}", file=sys.stderr, flush=True)

    return log
