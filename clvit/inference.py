"""Frames in, caveline probabilities out, at each frame's own resolution.

    >>> from clvit.inference import Predictor
    >>> predictor = Predictor.from_weights("runs/demo/best.safetensors")   # doctest: +SKIP
    >>> mask = predictor.mask(frame_rgb)                                    # doctest: +SKIP

The model runs at the size it was trained at (from the checkpoint's metadata); frames of any size
are resized to it and the logits resized back before the sigmoid.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .checkpoint import ModelMeta, load_model, read_meta
from .data.dataset import normalise, resize_image
from .errors import ClvitError

RUNTIMES = ("torch", "onnx", "openvino")


@contextlib.contextmanager
def _exported_onnx(checkpoint: Path) -> Iterator[Path]:
    """The checkpoint exported at its own size to a temporary ONNX file (the graph `clvit
    export` writes, so every runtime runs the same rewrites)."""
    from .export import export_onnx

    model, meta = load_model(checkpoint)
    with tempfile.TemporaryDirectory(prefix="clvit-onnx-") as tmp:
        yield export_onnx(model, Path(tmp) / "model.onnx", (meta.width, meta.height), meta=meta)


def runtime_for(path: str | Path) -> str:
    """The runtime a weights file is for, by its suffix: .onnx -> onnx, .xml -> openvino, else torch."""
    return {".onnx": "onnx", ".xml": "openvino"}.get(Path(path).suffix.lower(), "torch")


class Predictor:
    def __init__(self, run_logits: Callable[[torch.Tensor], torch.Tensor], meta: ModelMeta, runtime: str = "torch"):
        self._run_logits = run_logits
        self.meta = meta
        self.runtime = runtime
        self.last_latency_ms = 0.0  # model time of the last call, without pre/post-processing
        self.precision = "fp32"  # what the model computes in (OpenVINO may run bf16 or int8)

    @classmethod
    def from_model(cls, model: torch.nn.Module, meta: ModelMeta) -> Predictor:
        model.eval()
        device = next(model.parameters()).device
        if device.type == "cpu":  # a copy with batch norms fused, channels-last: same outputs, faster
            from .optimize import optimize_for_cpu

            model = optimize_for_cpu(model)

        def run(batch: torch.Tensor) -> torch.Tensor:
            with torch.inference_mode():
                return model(batch.to(device)).float().cpu()

        return cls(run, meta, "torch")

    @classmethod
    def from_weights(
        cls,
        path: str | Path,
        runtime: str | None = None,
        threads: int | None = None,
        device: str = "cpu",
        spin: bool = True,
        precision: str = "auto",
    ) -> Predictor:
        """A .safetensors checkpoint, an exported .onnx file or an OpenVINO .xml IR.

        `runtime`: torch, onnx (ONNX Runtime; `spin`: see clvit.export.session_options) or
        openvino (`precision`: see clvit.openvino_ir); by default the one the file is for. A
        checkpoint given to onnx or openvino is exported in memory first."""
        path = Path(path)
        runtime = runtime or runtime_for(path)
        if runtime not in RUNTIMES:
            raise ClvitError(f"runtime {runtime!r}: choose one of {', '.join(RUNTIMES)}")
        if threads is not None and threads < 0:  # torch and ONNX Runtime refuse it with a traceback
            raise ClvitError(f"threads {threads}: must be 1 or more (0 or none: the default)")
        if runtime != "openvino" and path.suffix == ".xml":
            raise ClvitError(f"{path}: an OpenVINO IR runs with --runtime openvino")
        if runtime == "openvino":
            return cls._openvino(path, precision, threads)
        if runtime == "onnx":
            from .export import load_onnx  # ONNX Runtime session with the checkpoint's metadata

            if path.suffix == ".onnx":
                runner = load_onnx(path, threads=threads, spin=spin)
            else:
                with _exported_onnx(path) as onnx_path:
                    runner = load_onnx(onnx_path, threads=threads, spin=spin)
            return cls(lambda batch: torch.from_numpy(runner.run(batch.numpy())), runner.meta, "onnx")
        if threads:
            torch.set_num_threads(threads)
        model, meta = load_model(path, device=device)
        return cls.from_model(model, meta)

    @classmethod
    def _openvino(cls, path: Path, precision: str, threads: int | None) -> Predictor:
        from . import openvino_ir

        if path.suffix == ".xml":
            runner = openvino_ir.load_openvino(path, precision=precision, threads=threads)
        elif path.suffix == ".onnx":
            from .export import read_onnx_meta

            runner = openvino_ir.compile_ir(
                openvino_ir.onnx_to_openvino(path), read_onnx_meta(path), path, precision, threads
            )
        else:
            with _exported_onnx(path) as onnx_path:
                ov_model = openvino_ir.onnx_to_openvino(onnx_path)
            runner = openvino_ir.compile_ir(ov_model, read_meta(path), path, precision, threads)
        predictor = cls(lambda batch: torch.from_numpy(runner.run(batch.numpy())), runner.meta, "openvino")
        predictor.precision = runner.precision
        return predictor

    def preprocess(self, frame: np.ndarray) -> torch.Tensor:
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ClvitError(f"expected an RGB uint8 frame (HxWx3), got {frame.dtype} array of shape {frame.shape}")
        return normalise(resize_image(frame, (self.meta.width, self.meta.height)), self.meta.mean, self.meta.std)

    def probabilities(self, frames: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Caveline probability maps (float32 HxW in [0, 1]), one per frame, at frame resolution."""
        if not len(frames):
            return []
        batch = torch.stack([self.preprocess(f) for f in frames])
        start = time.perf_counter()
        logits = self._run_logits(batch)
        self.last_latency_ms = (time.perf_counter() - start) * 1000 / len(frames)
        out = []
        for frame, logit in zip(frames, logits, strict=True):
            full = F.interpolate(logit[None], size=frame.shape[:2], mode="bilinear", align_corners=False)
            out.append(torch.sigmoid(full)[0, 0].numpy())
        return out

    def probability(self, frame: np.ndarray) -> np.ndarray:
        return self.probabilities([frame])[0]

    def mask(self, frame: np.ndarray) -> np.ndarray:
        """Binary caveline mask (uint8 {0, 1}) at the frame's resolution."""
        return (self.probability(frame) > self.meta.threshold).astype(np.uint8)
