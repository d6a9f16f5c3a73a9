"""Checkpoints: one .safetensors file whose header carries everything later commands need.

The metadata (model name, input size, normalisation, threshold, package version) lives under the
header key "clvit" as JSON, so `--weights FILE` is all that detect/eval/export ask for. Nothing
here unpickles: a checkpoint from a stranger cannot run code.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn as nn

from . import __version__
from .data.dataset import IMAGENET_MEAN, IMAGENET_STD
from .errors import ClvitError
from .io import write_bytes

META_KEY = "clvit"


@dataclass
class ModelMeta:
    model: str                      # registry name, e.g. "clvit-light"
    width: int = 960                # input size the model was trained at (frames are resized to it)
    height: int = 540
    mean: tuple = IMAGENET_MEAN
    std: tuple = IMAGENET_STD
    threshold: float = 0.5          # probability above which a pixel is caveline
    version: str = __version__
    model_kwargs: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)  # free-form: training sites, epoch, metrics

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "ModelMeta":
        """Parse the header's JSON. Keys this version does not know (written by a newer one) are
        dropped; a field of the wrong kind raises ValueError naming it, so a damaged header is
        an error here rather than a crash in whatever command reads the field later."""
        d = json.loads(text)
        if not isinstance(d, dict):
            raise ValueError("not a JSON object")
        for name, ok in _FIELD_CHECKS.items():
            if name in d and not ok(d[name]):
                raise ValueError(f"field {name!r} is {d[name]!r}")
        d["mean"], d["std"] = tuple(d["mean"]), tuple(d["std"])
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_size_px(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


_FIELD_CHECKS = {
    "model": lambda v: isinstance(v, str) and v != "",
    "width": _is_size_px,
    "height": _is_size_px,
    "mean": lambda v: isinstance(v, list) and len(v) == 3 and all(_is_number(x) for x in v),
    "std": lambda v: isinstance(v, list) and len(v) == 3 and all(_is_number(x) and x > 0 for x in v),
    "threshold": lambda v: _is_number(v) and 0.0 <= v <= 1.0,
    "version": lambda v: isinstance(v, str),
    "model_kwargs": lambda v: isinstance(v, dict),
    "extra": lambda v: isinstance(v, dict),
}


def tensors_to_bytes(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
    from safetensors.torch import save

    # safetensors refuses views and shared storage; give it plain contiguous copies.
    return save({k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}, metadata=metadata)


def _header(path: Path):
    """safe_open a checkpoint, turning a missing or damaged file into a one-line error."""
    from safetensors import SafetensorError, safe_open

    if not path.is_file():
        raise ClvitError(f"{path}: no such weights file")
    try:
        return safe_open(str(path), framework="pt")
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ClvitError(f"{path}: not a readable .safetensors checkpoint ({str(e).splitlines()[0]})") from None


def read_safetensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and header metadata of a .safetensors file, with one-line errors for bad files."""
    path = Path(path)
    with _header(path) as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata() or {}


def save_checkpoint(path: str | Path, model: nn.Module, meta: ModelMeta) -> Path:
    """Write model weights + metadata atomically (temp file, then rename)."""
    path = Path(path)
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    write_bytes(path, tensors_to_bytes(model.state_dict(), {META_KEY: meta.to_json()}))
    return path


def read_meta(path: str | Path) -> ModelMeta:
    path = Path(path)
    with _header(path) as f:
        return meta_from_header(f.metadata() or {}, path, "not a clvit checkpoint")


def meta_from_header(header: dict[str, str], path: Path, missing: str) -> ModelMeta:
    """The ModelMeta stored under META_KEY in a file's header (safetensors or ONNX metadata)."""
    if META_KEY not in header:
        raise ClvitError(f"{path}: {missing} (no '{META_KEY}' metadata)")
    try:
        return ModelMeta.from_json(header[META_KEY])
    except (ValueError, TypeError, KeyError) as e:
        raise ClvitError(f"{path}: damaged clvit metadata ({e})") from None


def load_model(path: str | Path, device: str | torch.device = "cpu", expect_model: str | None = None) -> tuple[nn.Module, ModelMeta]:
    """Rebuild the model a checkpoint was saved from and load its weights (eval mode)."""
    from .models import create_model

    path = Path(path)
    meta = read_meta(path)
    if expect_model is not None and meta.model != expect_model:
        raise ClvitError(f"{path}: checkpoint is of model {meta.model!r}, not {expect_model!r}")
    tensors, _ = read_safetensors(path)
    model = create_model(meta.model, **meta.model_kwargs)
    load_weights(model, tensors, path)
    return model.to(device).eval(), meta


def load_weights(model: nn.Module, tensors: dict[str, torch.Tensor], path: Path) -> None:
    """load_state_dict, with a one-line error when the file is for another architecture."""
    own = model.state_dict()
    missing = [k for k in own if k not in tensors]
    unexpected = [k for k in tensors if k not in own]
    wrong_shape = [k for k in own if k in tensors and tensors[k].shape != own[k].shape]
    if missing or unexpected or wrong_shape:
        detail = (f"missing {missing[0]!r}" if missing else f"unexpected {unexpected[0]!r}" if unexpected
                  else f"shape of {wrong_shape[0]!r}")
        raise ClvitError(f"{path}: weights do not fit model ({detail}; {len(missing)} missing, "
                         f"{len(unexpected)} unexpected, {len(wrong_shape)} mis-shaped tensors)")
    model.load_state_dict(tensors)
