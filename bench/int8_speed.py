"""OpenVINO IRs of one model in several precisions, timed round robin in one process: the ratio
of each to the first (bf16, say), which a loaded machine's drift leaves alone.

    .venv/bin/python bench/int8_speed.py light960.xml:bf16 light960-ptq.xml:int8 \\
        light960-qat.xml:int8 --threads 2 --rounds 30

Each argument is IR:PRECISION (see clvit.openvino_ir). The runners take turns on one random
frame of the IR's input size, after 3 untimed turns each; prints the median and fastest ms of
each and the ratio of its median to the first's, and `--json` the same as one JSON document.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("irs", nargs="+", metavar="IR:PRECISION")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    import numpy as np

    from clvit.bench import features_text
    from clvit.openvino_ir import load_openvino

    runners = {}
    for item in args.irs:
        path, precision = item.rsplit(":", 1)
        runners[item] = load_openvino(path, precision=precision, threads=args.threads)
    meta = next(iter(runners.values())).meta
    frame = np.random.default_rng(0).standard_normal((1, 3, meta.height, meta.width)).astype(np.float32)
    times_ms = {item: [] for item in runners}
    for round_ in range(3 + args.rounds):
        for item, runner in runners.items():
            start = time.perf_counter()
            runner.run(frame)
            if round_ >= 3:
                times_ms[item].append((time.perf_counter() - start) * 1000)
    first = statistics.median(next(iter(times_ms.values())))
    rows = [
        {
            "ir": item,
            "precision": runners[item].precision,
            "median_ms": round(statistics.median(t), 1),
            "min_ms": round(min(t), 1),
            "x_first": round(first / statistics.median(t), 3),
        }
        for item, t in times_ms.items()
    ]
    header = {"size": f"{meta.width}x{meta.height}", "threads": args.threads, "rounds": args.rounds}
    header.update(cpu=features_text(), load=os.getloadavg())
    if args.json:
        print(json.dumps({**header, "rows": rows}, indent=2))
        return
    print(header)
    for row in rows:
        print(
            f"{row['ir']:40s} {row['median_ms']:7.1f} ms median, {row['min_ms']:7.1f} fastest, "
            f"{row['x_first']:.2f}x the first"
        )


if __name__ == "__main__":
    main()
