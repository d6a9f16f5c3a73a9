"""clvit-light vs clvit-light-paper vs deeplabv3plus, timed round robin: steadier ratios on a
shared machine than timing one model after the other.

    .venv/bin/python bench/light_speed.py --threads 2 --rounds 5
    .venv/bin/python bench/light_speed.py --threads 1 --rounds 5   # + CPU ms: an idle-core estimate

Every round runs each (model, runtime) once, so a burst of load from other jobs hits all of
them alike. Per pair: the fastest and the median wall ms, FPS from the fastest, the FPS ratio to
deeplabv3plus in the same runtime, and the median process CPU ms per forward (with one thread,
the time the frame costs the core whatever else the machine runs; with more, spinning worker
threads inflate it). Batch 1, random weights and input (speed does not depend on them).
Prints a table, or JSON with --json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

REFERENCE = "deeplabv3plus"


def build_runners(
    models: list[str], runtimes: list[str], size: tuple[int, int], threads: int, tmp: Path, ort_spinning: bool = False
) -> dict:
    """(model, runtime) -> a function running one forward on a fixed random frame."""
    import onnxruntime as ort

    from clvit.export import export_onnx, session_options
    from clvit.models import create_model

    width, height = size
    x = torch.randn(1, 3, height, width, generator=torch.Generator().manual_seed(0))
    runners = {}
    for name in models:
        model = create_model(name).eval()
        if "torch" in runtimes:

            def forward(model=model):
                with torch.inference_mode():
                    model(x)

            runners[(name, "torch")] = forward
        if "onnx" in runtimes:
            path = tmp / f"{name}.onnx"
            export_onnx(model, path, size=size)  # the export `clvit bench --runtime onnx` times
            # sleeping workers by default: here several sessions take turns, and a spinning one
            # keeps its threads busy after its run, slowing the next model's
            options = session_options(threads, spin=ort_spinning)
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            feed = {session.get_inputs()[0].name: x.numpy()}
            runners[(name, "onnx")] = lambda session=session, feed=feed: session.run(None, feed)
    return runners


def measure(runners: dict, rounds: int) -> dict:
    wall = {key: [] for key in runners}
    cpu = {key: [] for key in runners}
    for run in runners.values():
        run()  # warm-up: allocator, oneDNN primitive caches, ORT arenas
    for _ in range(rounds):
        for key, run in runners.items():
            c0, t0 = time.process_time(), time.perf_counter()
            run()
            wall[key].append(1000 * (time.perf_counter() - t0))
            cpu[key].append(1000 * (time.process_time() - c0))
    rows = []
    for (name, runtime), times in wall.items():
        rows.append(
            {
                "model": name,
                "runtime": runtime,
                "wall_ms_min": round(min(times), 1),
                "wall_ms_median": round(statistics.median(times), 1),
                "cpu_ms_median": round(statistics.median(cpu[(name, runtime)]), 1),
                "fps": round(1000 / min(times), 2),
                "rounds": rounds,
            }
        )
    for row in rows:
        ref = next((r for r in rows if r["model"] == REFERENCE and r["runtime"] == row["runtime"]), None)
        row["fps_ratio_vs_deeplabv3plus"] = round(row["fps"] / ref["fps"], 2) if ref else None
    return rows


def main() -> None:
    from clvit.io import parse_size

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="clvit-light,clvit-light-paper,deeplabv3plus")
    ap.add_argument("--runtimes", default="torch,onnx")
    ap.add_argument("--size", default="960x540", help="WIDTHxHEIGHT px")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument(
        "--spin",
        action="store_true",
        help="ONNX Runtime worker threads spin while idle (its default and clvit's; off here "
        "because the sessions take turns)",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    models = [m for m in args.models.split(",") if m]
    if REFERENCE not in models:
        models.append(REFERENCE)
    with tempfile.TemporaryDirectory(prefix="clvit-light-speed-") as tmp:
        runners = build_runners(
            models, args.runtimes.split(","), parse_size(args.size), args.threads, Path(tmp), ort_spinning=args.spin
        )
        rows = measure(runners, args.rounds)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    spin = "ORT threads spin when idle" if args.spin else "ORT threads sleep when idle (default)"
    print(f"{args.size}, batch 1, {args.threads} threads, {args.rounds} rounds round robin, {spin}")
    print(f"{'model':<20}{'runtime':<8}{'min ms':>9}{'median ms':>11}{'CPU ms':>9}{'FPS':>8}{'x DLv3+':>9}")
    for r in rows:
        print(
            f"{r['model']:<20}{r['runtime']:<8}{r['wall_ms_min']:>9.1f}{r['wall_ms_median']:>11.1f}"
            f"{r['cpu_ms_median']:>9.1f}{r['fps']:>8.2f}{r['fps_ratio_vs_deeplabv3plus']:>9.2f}"
        )


if __name__ == "__main__":
    main()
