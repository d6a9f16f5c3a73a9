"""Does the fast clvit-light detect as well as the paper's architecture (clvit-light-paper)?

    .venv/bin/python bench/quality_light_vs_paper.py --out runs/quality --epochs 15

Renders the synthetic three-cave dataset (not the paper's footage), trains both models from
scratch on Florida + Spain with the same recipe, seed and number of optimiser steps (epochs x
steps per epoch; equal steps is fair on a shared machine where equal minutes are not), and
scores the *last* checkpoint of each on the held-out Mexico (the best-by-validation checkpoint
would be chosen on the test site itself; its scores are printed too, for reference). The fast
model is also scored through ONNX Runtime, the runtime it is meant to run in. One JSON line
per model goes to OUT/quality.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

MODELS = ("clvit-light", "clvit-light-paper")
KEYS = ("iou", "tolerance_f1", "f1", "precision", "recall", "mean_iou")


def main() -> None:
    from clvit.checkpoint import load_model
    from clvit.data.synth import write_dataset
    from clvit.evaluate import evaluate
    from clvit.export import export_onnx
    from clvit.io import write_json
    from clvit.train import TrainConfig, train

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/quality")
    ap.add_argument("--per-site", type=int, default=80, help="frames rendered per site")
    ap.add_argument("--epochs", type=int, default=15, help="epochs of (2 x per-site / batch) steps, both models")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is steadier on a shared machine)")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", help="an already rendered dataset root (default: OUT/data, rendered if missing)")
    ap.add_argument("--model-kwargs", default="{}", help="JSON constructor arguments for every model (a variant)")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    size = (320, 180)
    data = Path(args.data) if args.data else out / "data"
    if not (data / "mexico" / "lines.jsonl").exists():
        write_dataset(
            data, ["florida", "spain", "mexico"], per_site=args.per_site, size=size, seed=args.seed, progress=False
        )
    results = {}
    for name in args.models.split(","):
        t0 = time.perf_counter()
        cfg = TrainConfig(
            model=name,
            data=str(data),
            train_sites=["florida", "spain"],
            val_site="mexico",
            out=str(out / name),
            size=size,
            epochs=args.epochs,
            batch=args.batch,
            seed=args.seed,
            model_kwargs=json.loads(args.model_kwargs),
            progress=False,
        )
        result = train(cfg)
        row = {
            "model": name,
            "steps": result.history[-1]["step"],
            "train_minutes": round(result.history[-1]["seconds"] / 60, 1),
            "wall_minutes": round((time.perf_counter() - t0) / 60, 1),
        }
        for which, path in (("last", result.last), ("best", result.best)):
            scores = evaluate(path, data, ["mexico"], progress=False)["sites"]["mexico"]
            row[which] = {k: round(scores[k], 4) for k in KEYS}
        if name == "clvit-light":
            model, meta = load_model(result.last)
            onnx_path = export_onnx(model, out / name / "last.onnx", size=size, meta=meta)
            scores = evaluate(onnx_path, data, ["mexico"], runtime="onnx", progress=False)["sites"]["mexico"]
            row["last_onnx"] = {k: round(scores[k], 4) for k in KEYS}
        results[name] = row
        print(json.dumps(row), flush=True)
        write_json(out / "quality.json", results)


if __name__ == "__main__":
    main()
