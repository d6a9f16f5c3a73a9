"""`clvit models`: what the registry holds."""

from __future__ import annotations

from ._common import report


def add_command(sub) -> None:
    p = sub.add_parser("models", help="list the registered models with their parameter counts")
    p.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    p.set_defaults(handler=run_models)


def run_models(args) -> int:
    from ..models import create_model, list_models

    rows = []
    for name in list_models():
        model = create_model(name)
        params = sum(p.numel() for p in model.parameters())
        rows.append({"model": name, "params": params, "size_mb": round(params * 4 / 1e6, 1)})
    lines = [f"{'model':<22}{'params (M)':>12}{'fp32 MB':>10}"]
    lines += [f"{r['model']:<22}{r['params'] / 1e6:>12.2f}{r['size_mb']:>10.1f}" for r in rows]
    report(args, rows, "\n".join(lines))
    return 0
