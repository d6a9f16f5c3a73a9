"""Frames in, caveline probabilities out, at each frame's own resolution.

    >>> from clvit.inference import Predictor
    >>> predictor = Predictor.from_weights("runs/demo/best.safetensors")   # doctest: +SKIP
    >>> mask = predictor.mask(frame_rgb)                                    # doctest: +SKIP

The model runs at the size it was trained at (from the checkpoint's metadata); frames of any size
are resized to it and the logits resized back before the sigmoid.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .checkpoint import ModelMeta, load_model
from .data.dataset import normalise, resize_image
from .errors import ClvitError

RUNTIMES = ("torch", "onnx")


class Predictor:
    def __init__(self, run_logits: Callable[[torch.Tensor], torch.Tensor], meta: ModelMeta, runtime: str = "torch"):
        self._run_logits = run_logits
        self.meta = meta
        self.runtime = runtime
        self.last_latency_ms = 0.0  # model time of the last call, without pre/post-processing

    @classmethod
    def from_model(cls, model: torch.nn.Module, meta: ModelMeta) -> "Predictor":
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
    def from_weights(cls, path: str | Path, runtime: str = "torch", threads: int | None = None,
                     device: str = "cpu", spin: bool = True) -> "Predictor":
        """A .safetensors checkpoint (runtime torch) or an exported .onnx file (runtime onnx;
        `spin`: see clvit.export.session_options)."""
        if runtime not in RUNTIMES:
            raise ClvitError(f"runtime {runtime!r}: choose one of {', '.join(RUNTIMES)}")
        if threads is not None and threads < 0:  # torch and ONNX Runtime refuse it with a traceback
            raise ClvitError(f"threads {threads}: must be 1 or more (0 or none: the default)")
        path = Path(path)
        if runtime == "onnx" or path.suffix == ".onnx":
            from .export import load_onnx  # ONNX Runtime session with the checkpoint's metadata

            runner = load_onnx(path, threads=threads, spin=spin)
            return cls(lambda batch: torch.from_numpy(runner.run(batch.numpy())), runner.meta, "onnx")
        if threads:
            torch.set_num_threads(threads)
        model, meta = load_model(path, device=device)
        return cls.from_model(model, meta)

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
        for frame, logit in zip(frames, logits):
            full = F.interpolate(logit[None], size=frame.shape[:2], mode="bilinear", align_corners=False)
            out.append(torch.sigmoid(full)[0, 0].numpy())
        return out

    def probability(self, frame: np.ndarray) -> np.ndarray:
        return self.probabilities([frame])[0]

    def mask(self, frame: np.ndarray) -> np.ndarray:
        """Binary caveline mask (uint8 {0, 1}) at the frame's resolution."""
        return (self.probability(frame) > self.meta.threshold).astype(np.uint8)
