"""Checkpoints: one .safetensors file whose header carries everything later commands need.

The metadata (model name, input size, normalisation, threshold, package version) lives under the
header key "clvit" as JSON, so `--weights FILE` is all that detect/eval/export ask for. Nothing
here unpickles: a checkpoint from a stranger cannot run code, nor make us allocate at will:

1. the metadata is checked against a schema with bounds (`MetaSchema`: sizes 16..8192 px, three
   means in [0, 1], three standard deviations in [1e-3, 10], a threshold strictly between 0 and
   1, constructor arguments that are plain JSON values);
2. the model is first built on PyTorch's "meta" device (shapes, no memory) and run once there at
   the metadata's input size: unknown, negative or unworkable `model_kwargs` fail here, and a
   model over `MAX_MODEL_PARAMETERS` is refused before a byte is allocated;
3. only then is the real model built and the file's tensors loaded into it.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from . import __version__
from .data.frames import IMAGENET_MEAN, IMAGENET_STD
from .errors import ClvitError, quote_path
from .io import MAX_SIZE_PX, MIN_SIZE_PX, write_bytes

if TYPE_CHECKING:  # torch is imported where a model is built: reading metadata needs none of it
    import torch
    import torch.nn as nn

META_KEY = "clvit"
# 500 M parameters = 2 GB of fp32 weights; the largest registered model (dpt) has 134 M.
MAX_MODEL_PARAMETERS = 500_000_000


@dataclass
class ModelMeta:
    model: str  # registry name, e.g. "clvit-light"
    width: int = 960  # input size the model was trained at (frames are resized to it)
    height: int = 540
    mean: tuple = IMAGENET_MEAN
    std: tuple = IMAGENET_STD
    threshold: float = 0.5  # probability above which a pixel is caveline
    version: str = __version__
    model_kwargs: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)  # free-form: training sites, epoch, metrics

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> ModelMeta:
        """Parse and check against MetaSchema (pydantic.ValidationError when out of bounds)."""
        return cls(**dict(MetaSchema.model_validate_json(text)))


_Unit = Annotated[float, Field(ge=0.0, le=1.0)]
_Spread = Annotated[float, Field(ge=1e-3, le=10.0)]
_Side = Annotated[int, Field(ge=MIN_SIZE_PX, le=MAX_SIZE_PX)]
_Scalar = bool | int | float | str | None


class MetaSchema(BaseModel):
    """What a ModelMeta read from a file may hold (JSON types exactly: "960" is not a width)."""

    model_config = ConfigDict(strict=True, extra="ignore", protected_namespaces=(), allow_inf_nan=False)
    model: str = Field(min_length=1, max_length=200)
    width: _Side = 960
    height: _Side = 540
    mean: tuple[_Unit, _Unit, _Unit]  # required: a default would silently misread another normalisation
    std: tuple[_Spread, _Spread, _Spread]
    threshold: float = Field(0.5, gt=0.0, lt=1.0)
    version: str = Field("unknown", max_length=200)
    model_kwargs: dict[str, _Scalar | list[_Scalar]] = {}
    extra: dict = {}


def _schema_problem(e: ValidationError) -> str:
    """'width: Input should be greater than or equal to 16 (got 0)' for the first problem."""
    first = e.errors()[0]
    # a field, or a field and its key or index; a model_kwargs value's loc goes on with the
    # union member that refused it ("bool", its first), which says nothing to the user
    where = ".".join(str(part) for part in first["loc"][:2])
    got = repr(first.get("input"))
    got = got if len(got) <= 40 else got[:37] + "..."
    return f"{where + ': ' if where else ''}{first['msg']}" + (f" (got {got})" if where else "")


def check_model(name: str, kwargs: dict, size: tuple[int, int], where: str) -> int:
    """Build model `name` with `kwargs` on the meta device and run it once at `size` = (width,
    height), allocating nothing; return its parameter count. ClvitError (prefixed `where`) for
    an unknown model, arguments the constructor refuses, a model that cannot run at that size,
    or one over MAX_MODEL_PARAMETERS."""
    import torch

    from .models import create_model

    try:
        with torch.device("meta"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "zero-element tensors", for a size the run below refuses
            model = create_model(name, **kwargs)
            n_parameters = sum(p.numel() for p in model.parameters())
            if n_parameters > MAX_MODEL_PARAMETERS:
                raise ClvitError(
                    f"model_kwargs {json.dumps(kwargs)} make {name} {n_parameters:,} parameters "
                    f"(at most {MAX_MODEL_PARAMETERS:,})"
                )
            model.eval()(torch.empty(1, 3, size[1], size[0]))
    except ClvitError as e:
        raise ClvitError(f"{where}: {e}") from None
    except Exception as e:  # TypeError (unknown argument), RuntimeError (negative size), ...
        detail = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ClvitError(
            f"{where}: model {name!r} with model_kwargs {json.dumps(kwargs)} cannot be built "
            f"or run at {size[0]}x{size[1]} ({type(e).__name__}: {detail[:200]})"
        ) from None
    return n_parameters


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
        raise ClvitError(f"{quote_path(path)}: {missing} (no '{META_KEY}' metadata)")
    try:
        return ModelMeta.from_json(header[META_KEY])
    except ValidationError as e:
        raise ClvitError(f"{quote_path(path)}: damaged clvit metadata ({_schema_problem(e)})") from None


def load_model(
    path: str | Path, device: str | torch.device = "cpu", expect_model: str | None = None
) -> tuple[nn.Module, ModelMeta]:
    """Rebuild the model a checkpoint was saved from and load its weights (eval mode)."""
    from .models import create_model

    path = Path(path)
    meta = read_meta(path)
    if expect_model is not None and meta.model != expect_model:
        raise ClvitError(f"{quote_path(path)}: checkpoint is of model {meta.model!r}, not {expect_model!r}")
    check_model(meta.model, meta.model_kwargs, (meta.width, meta.height), quote_path(path))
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
        detail = (
            f"missing {missing[0]!r}"
            if missing
            else f"unexpected {unexpected[0]!r}"
            if unexpected
            else f"shape of {wrong_shape[0]!r}"
        )
        raise ClvitError(
            f"{path}: weights do not fit model ({detail}; {len(missing)} missing, "
            f"{len(unexpected)} unexpected, {len(wrong_shape)} mis-shaped tensors)"
        )
    model.load_state_dict(tensors)
