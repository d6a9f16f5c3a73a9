"""ONNX export, and the ONNX Runtime runner behind `Predictor(runtime="onnx")`.

    >>> from clvit.checkpoint import load_model
    >>> from clvit.export import export_onnx, load_onnx
    >>> model, meta = load_model("best.safetensors")                  # doctest: +SKIP
    >>> export_onnx(model, "model.onnx", size=(960, 540), meta=meta)   # doctest: +SKIP
    >>> logits = load_onnx("model.onnx").run(batch_nchw_float32)       # doctest: +SKIP

The .onnx file carries the checkpoint's ModelMeta (JSON under the metadata key "clvit"), so
`--weights model.onnx` is all `clvit detect` needs. Input "image" (B,3,H,W) float32 normalised
with meta.mean/std, output "logits" (B,1,H,W).

A fixed-size export uses the TorchScript exporter (fast, opsets 14..20, the widest TensorRT
support); `dynamic=True` (any height and width, 64..1920) uses the torch.export-based exporter,
because tracing bakes the attention reshapes to the example size. The batch is 1 in both: the
runner feeds a batch frame by frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

from .checkpoint import META_KEY, ModelMeta, meta_from_header
from .errors import ClvitError
from .io import write_bytes

INPUT_NAME, OUTPUT_NAME = "image", "logits"
DEFAULT_OPSET = 17
DYNAMIC_MIN_OPSET = 18  # the torch.export-based exporter starts there
MODEL_SIDES_PX = (64, 1920)  # the input sides a model runs at by choice: --dynamic's range, --input-size's


def export_onnx(
    model,
    path: str | os.PathLike,
    size: tuple[int, int] = (960, 540),
    dynamic: bool = False,
    meta: ModelMeta | None = None,
    opset: int | None = None,
) -> Path:
    """Export `model` (B,3,H,W) -> (B,1,H,W) to ONNX at `size` = (width, height), check it with
    onnx.checker, store `meta` (with width/height set to `size`) in its metadata, and write it
    atomically. `dynamic` leaves height and width free (batch 1). Without `meta` a default
    ModelMeta (ImageNet normalisation, threshold 0.5) is stored."""
    import onnx
    import torch

    from .optimize import for_onnx_runtime  # torch: only exporting needs it, not running an export

    path = Path(path)
    width, height = size
    opset = opset or (DYNAMIC_MIN_OPSET if dynamic else DEFAULT_OPSET)
    if dynamic and opset < DYNAMIC_MIN_OPSET:
        raise ClvitError(f"opset {opset}: a --dynamic export needs opset {DYNAMIC_MIN_OPSET} or later")
    if not dynamic and not 14 <= opset <= 20:
        raise ClvitError(f"opset {opset}: choose 14..20 (attention needs 14)")
    model = getattr(model, "module", model).cpu().eval()
    meta = meta or ModelMeta(model=type(model).__name__)
    model = for_onnx_runtime(model)  # the same function, in ops ONNX Runtime runs faster

    with tempfile.TemporaryDirectory(prefix="clvit-export-") as tmp:
        tmp_path = Path(tmp) / "model.onnx"
        # batch stays 1 (the runner loops over frames): CL-ViT's refiner builds per-sample conv
        # weights, and a convolution's group count cannot be symbolic in ONNX
        example = torch.randn(1, 3, height, width)
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()) as chatter:
            warnings.simplefilter("ignore")
            try:
                common = dict(input_names=[INPUT_NAME], output_names=[OUTPUT_NAME], opset_version=opset)
                if dynamic:
                    height_dim = torch.export.Dim("height", min=MODEL_SIDES_PX[0], max=MODEL_SIDES_PX[1])
                    width_dim = torch.export.Dim("width", min=MODEL_SIDES_PX[0], max=MODEL_SIDES_PX[1])
                    forward_arg = next(iter(_forward_parameters(model)))
                    shapes = {forward_arg: {2: height_dim, 3: width_dim}}
                    torch.onnx.export(
                        model,
                        (example,),
                        str(tmp_path),
                        **common,
                        dynamo=True,
                        external_data=False,
                        dynamic_shapes=shapes,
                    )
                else:
                    torch.onnx.export(
                        model, (example,), str(tmp_path), **common, dynamo=False, do_constant_folding=True
                    )
            except Exception as e:  # the exporters raise many kinds; the first line says what
                sys.stderr.write(chatter.getvalue())
                first_line = re.sub(r"\x1b\[[0-9;]*m", "", str(e).splitlines()[0])  # no terminal colours
                hint = (
                    "; torch.export could not make every size of this model symbolic: export at a fixed "
                    "size (--size WxH) instead"
                    if dynamic
                    else ""
                )
                raise ClvitError(f"{path}: ONNX export failed ({type(e).__name__}: {first_line}){hint}") from e
        proto = onnx.load(str(tmp_path))

    # the runner resizes frames to meta.width x meta.height: for a fixed export that is `size`
    meta = dataclasses.replace(
        meta, width=width, height=height, extra={**meta.extra, "onnx": {"opset": opset, "dynamic": dynamic}}
    )
    onnx.helper.set_model_props(proto, {META_KEY: meta.to_json()})
    onnx.checker.check_model(proto)
    write_bytes(path, proto.SerializeToString())
    return path


def _forward_parameters(model):
    import inspect

    return inspect.signature(model.forward).parameters


class OnnxRunner:
    """An ONNX Runtime session that maps a normalised float32 batch to logits."""

    def __init__(self, session, meta: ModelMeta, path: Path):
        self.session = session
        self.meta = meta
        self.path = path
        shape = session.get_inputs()[0].shape
        self.fixed_batch = shape[0] if isinstance(shape[0], int) else None

    def run(self, batch_nchw: np.ndarray) -> np.ndarray:
        batch_nchw = np.ascontiguousarray(batch_nchw, dtype=np.float32)
        if self.fixed_batch == 1 and len(batch_nchw) > 1:  # a fixed-size export takes one frame
            return np.concatenate([self.run(b[None]) for b in batch_nchw])
        try:
            return self.session.run([OUTPUT_NAME], {INPUT_NAME: batch_nchw})[0]
        except Exception as e:  # onnxruntime's errors are not a public class hierarchy
            raise ClvitError(
                f"{self.path}: ONNX Runtime could not run this input "
                f"{tuple(batch_nchw.shape)} ({str(e).splitlines()[0]})"
            ) from None


def read_onnx_meta(path: str | os.PathLike) -> ModelMeta:
    """The ModelMeta stored in an exported .onnx file."""
    import onnx

    path = Path(path)
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except FileNotFoundError:
        raise ClvitError(f"{path}: no such ONNX file") from None
    except Exception as e:
        raise ClvitError(
            f"{path}: not a readable ONNX model ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
        ) from None
    props = {p.key: p.value for p in proto.metadata_props}
    return meta_from_header(props, path, "not exported by 'clvit export'")


def session_options(threads: int | None = None, spin: bool = True):
    """ONNX Runtime session options for CPU inference, shared by `load_onnx` and `clvit bench`.

    `spin`: between ops, idle worker threads spin (ONNX Runtime's default) instead of sleeping.
    Spinning is fastest when the model has the cores to itself (clvit-light, 2 threads: 50 vs
    57 ms per frame) and slowest when other processes want them (196 vs 122 ms, loaded)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    options.log_severity_level = 3  # warnings about unused initialisers are noise to a user
    return options


def load_onnx(path: str | os.PathLike, threads: int | None = None, spin: bool = True) -> OnnxRunner:
    """An ONNX Runtime (CPU) runner for a file written by `export_onnx` (see `session_options`)."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise ClvitError(f"{path}: no such ONNX file")
    meta = read_onnx_meta(path)
    options = session_options(threads, spin)
    try:
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as e:
        raise ClvitError(f"{path}: ONNX Runtime cannot load it ({str(e).splitlines()[0]})") from None
    return OnnxRunner(session, meta, path)


def parity_max_abs_diff(model, runner: OnnxRunner, size: tuple[int, int], batch: int = 1, seed: int = 0) -> float:
    """Largest |logit difference| between PyTorch and ONNX Runtime on one random batch."""
    import torch

    width, height = size
    x = torch.randn(batch, 3, height, width, generator=torch.Generator().manual_seed(seed))
    with torch.inference_mode():
        expected = model.eval()(x).float().numpy()
    return float(np.abs(runner.run(x.numpy()) - expected).max())
