"""The checkpoint that ships with clvit: a start for `detect`, `follow` and `weak init` when no
weights are given, so a new user sees detections on their own video in the first minute.

It is `clvit-light-lite0` (EfficientNet-Lite0 encoder from ImageNet weights) trained on rendered
frames only: the broad renderer's space without three held-out families, plus the three site
styles. Its data, recipe, scores per held-out family and limits are in docs/model-card.md; for
real footage, fine-tune it on your own labels (`clvit weak init PROJ --pool FRAMES` starts there).

Stored in half precision (fp16) to stay small; `load_model` reads it into fp32 models.

    python -m clvit.shipped RUN/best.safetensors     # (maintainers) store a new start
"""

from __future__ import annotations

import sys
from pathlib import Path

SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "clvit-light-lite0-broad.safetensors"


def weights_or_shipped(weights: str | Path | None) -> Path:
    """`weights` as a Path, or the shipped checkpoint (with a note on stderr) when it is None."""
    if weights is not None:
        return Path(weights)
    print(
        f"note: no --weights given: using the shipped checkpoint {SHIPPED_WEIGHTS.name} "
        "(trained on rendered frames only; docs/model-card.md)",
        file=sys.stderr,
    )
    return SHIPPED_WEIGHTS


def halve_checkpoint(source: str | Path, out: str | Path) -> Path:
    """Copy checkpoint `source` to `out` with its floating-point tensors in fp16 (integer tensors,
    such as batch-norm step counts, unchanged) and its metadata as is."""
    from .checkpoint import read_meta, read_safetensors, tensors_to_bytes
    from .io import write_bytes

    read_meta(source)  # refuse a file that is not a clvit checkpoint
    tensors, header = read_safetensors(source)
    halved = {k: v.half() if v.is_floating_point() else v for k, v in tensors.items()}
    write_bytes(Path(out), tensors_to_bytes(halved, header))
    return Path(out)


def main(argv: list[str] | None = None) -> int:
    from .errors import ClvitError

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m clvit.shipped RUN/best.safetensors", file=sys.stderr)
        return 2
    try:
        out = halve_checkpoint(args[0], SHIPPED_WEIGHTS)
    except ClvitError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{out} ({out.stat().st_size / 2**20:.1f} MiB, fp16)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
