"""One model as this checkout builds it vs as another checkout does, in ONNX Runtime, timed
round robin in one process: the ratio a refactor must keep near 1 on a shared machine.

    .venv/bin/python bench/ab_speed.py --baseline /work/main --model clvit-light --rounds 20

Each checkout exports the model (random weights: speed does not depend on them) at --size in
its own process, with its own `clvit`; the two sessions (--threads each, idle workers sleeping)
then take turns on one random frame. Prints the median and fastest ms of each and the ratio of
the medians (this checkout / baseline).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EXPORT = """
import sys, torch
from clvit.export import export_onnx
from clvit.models import create_model
torch.manual_seed(0)
width, height = map(int, sys.argv[3].split("x"))
export_onnx(create_model(sys.argv[1]).eval(), sys.argv[2], size=(width, height))
"""


def export(checkout: Path, model: str, path: Path, size: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    subprocess.run([sys.executable, "-c", EXPORT, model, str(path), size], env=env, check=True, cwd=checkout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True, help="the other checkout's root")
    parser.add_argument("--model", default="clvit-light")
    parser.add_argument("--size", default="960x540", help="WIDTHxHEIGHT px")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=20)
    args = parser.parse_args()

    import numpy as np
    import onnxruntime as ort

    from clvit.export import session_options

    width, height = map(int, args.size.split("x"))
    frame = np.random.default_rng(0).standard_normal((1, 3, height, width)).astype(np.float32)
    with tempfile.TemporaryDirectory(prefix="clvit-ab-") as tmp:
        sessions = {}
        for label, checkout in (("this", Path.cwd()), ("baseline", args.baseline)):
            path = Path(tmp) / f"{label}.onnx"
            export(checkout.resolve(), args.model, path, args.size)
            sessions[label] = ort.InferenceSession(
                str(path), session_options(args.threads, spin=False), providers=["CPUExecutionProvider"]
            )
    for session in sessions.values():  # warm-up
        session.run(None, {"image": frame})
    wall_s: dict[str, list[float]] = {label: [] for label in sessions}
    for round_index in range(args.rounds):
        order = list(sessions) if round_index % 2 == 0 else list(sessions)[::-1]
        for label in order:
            start = time.perf_counter()
            sessions[label].run(None, {"image": frame})
            wall_s[label].append(time.perf_counter() - start)
    for label, times in wall_s.items():
        print(f"{label:9s} median {1000 * statistics.median(times):7.1f} ms   fastest {1000 * min(times):7.1f} ms")
    ratio = statistics.median(wall_s["this"]) / statistics.median(wall_s["baseline"])
    print(f"ratio of medians (this / baseline): {ratio:.3f}")


if __name__ == "__main__":
    main()
