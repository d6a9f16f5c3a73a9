"""Frames in, caveline probabilities out, at each frame's own resolution.

    >>> from clvit.inference import Predictor
    >>> predictor = Predictor.from_weights("runs/demo/best.safetensors")   # doctest: +SKIP
    >>> mask = predictor.mask(frame_rgb)                                    # doctest: +SKIP

The model runs at the size it was trained at (from the checkpoint's metadata); frames of any size
are resized to it and the logits resized back before the sigmoid.

A stream of frames keeps several in the model at once where the runtime can (OpenVINO compiled
with `streams=N`: N requests, the threads shared out among them), and yields each frame's map
in input order, the same maps as one frame at a time:

    >>> predictor = Predictor.from_weights("light.xml", threads=2, streams=2)   # doctest: +SKIP
    >>> for frame, probability in predictor.probabilities_stream(frames):       # doctest: +SKIP
    ...     ...
"""

from __future__ import annotations

import contextlib
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .checkpoint import ModelMeta, load_model, read_meta
from .data.frames import normalise, resize_image, resize_logits, sigmoid
from .errors import ClvitError

if TYPE_CHECKING:  # an exported model (ONNX Runtime, OpenVINO) runs without torch
    import torch

RUNTIMES = ("torch", "onnx", "openvino")


@contextlib.contextmanager
def _exported_onnx(checkpoint: Path, size: tuple[int, int] | None = None) -> Iterator[Path]:
    """The checkpoint exported at `size` (default its own) to a temporary ONNX file (the graph
    `clvit export` writes, so every runtime runs the same rewrites)."""
    from .export import export_onnx

    model, meta = load_model(checkpoint)
    with tempfile.TemporaryDirectory(prefix="clvit-onnx-") as tmp:
        yield export_onnx(model, Path(tmp) / "model.onnx", size or (meta.width, meta.height), meta=meta)


def _at_size(meta: ModelMeta, path: Path, size: tuple[int, int] | None) -> ModelMeta:
    """`meta` of the model of `path` asked to run at `size`. A checkpoint runs at any size (an
    exported graph of it is made at `size`), and so does a dynamic ONNX export (`clvit export
    --dynamic`); a fixed-size export only at the size it was exported at."""
    if size is None or size == (meta.width, meta.height):
        return meta
    if path.suffix not in (".onnx", ".xml") or meta.extra.get("onnx", {}).get("dynamic") is True:
        return replace(meta, width=size[0], height=size[1])
    raise ClvitError(
        f"{path}: exported to run at {meta.width}x{meta.height}, not {size[0]}x{size[1]}; give the "
        "checkpoint (.safetensors) or export it again with --size"
    )


def _exported_meta(path: Path) -> ModelMeta:
    """The metadata of an exported .onnx or .xml file, read without compiling it."""
    if path.suffix == ".onnx":
        from .export import read_onnx_meta

        return read_onnx_meta(path)
    from .openvino_ir import read_ir_meta

    return read_ir_meta(path)


def default_streams(runtime: str, threads: int | None) -> int:
    """Frames in the model at once when the user does not say: two 1-thread OpenVINO requests
    on two cores keep both busy without the barriers a 2-thread request waits at (see
    BENCHMARKS.md); torch and ONNX Runtime run one frame at a time."""
    return 1 if runtime != "openvino" or threads == 1 else 2


def runtime_for(path: str | Path) -> str:
    """The runtime a weights file is for, by its suffix: .onnx -> onnx, .xml -> openvino, else torch."""
    return {".onnx": "onnx", ".xml": "openvino"}.get(Path(path).suffix.lower(), "torch")


def leave_cores_to_runtime(predictor: Predictor) -> None:
    """With ONNX Runtime or OpenVINO running the model, torch has no work in the frame loop,
    but if something imported it, its idle threads may spin on the cores the model's runtime
    needs. So torch, where loaded, gets one thread (a process-wide setting: for commands that
    run one model on footage, such as detect and follow)."""
    if predictor.runtime != "torch" and "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


class Predictor:
    def __init__(self, run_logits: Callable[[np.ndarray], np.ndarray], meta: ModelMeta, runtime: str = "torch"):
        """`run_logits`: a float32 (N, 3, H, W) batch at the model's size -> (N, 1, h, w) logits."""
        self._run_logits = run_logits
        self.meta = meta
        self.runtime = runtime
        self.last_latency_ms = 0.0  # model time of the last call, without pre/post-processing
        self.precision = "fp32"  # what the model computes in (OpenVINO may run bf16 or int8)
        self.streams = 1  # frames `probabilities_stream` keeps in the model at once
        self._openvino = None  # the OpenVinoRunner, whose compiled model can take several requests

    @classmethod
    def from_model(cls, model: torch.nn.Module, meta: ModelMeta) -> Predictor:
        import torch

        model.eval()
        device = next(model.parameters()).device
        if device.type == "cpu":  # a copy with batch norms fused, channels-last: same outputs, faster
            from .optimize import optimize_for_cpu

            model = optimize_for_cpu(model)

        def run(batch: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                return model(torch.from_numpy(batch).to(device)).float().cpu().numpy()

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
        streams: int = 1,
        size: tuple[int, int] | None = None,
    ) -> Predictor:
        """A .safetensors checkpoint, an exported .onnx file or an OpenVINO .xml IR.

        `runtime`: torch, onnx (ONNX Runtime; `spin`: see clvit.export.session_options) or
        openvino (`precision`: see clvit.openvino_ir; `streams`: frames in the model at once in
        `probabilities_stream`, the `threads` shared out among them); by default the one the
        file is for. A checkpoint given to onnx or openvino is exported in memory first.
        `size` (width, height): run a checkpoint at this input instead of the size it was trained
        at (a smaller one is faster and less accurate; docs/model-card.md measures the shipped one);
        an exported file runs only at its own, a dynamic ONNX export at any."""
        path = Path(path)
        runtime = runtime or runtime_for(path)
        if runtime not in RUNTIMES:
            raise ClvitError(f"runtime {runtime!r}: choose one of {', '.join(RUNTIMES)}")
        if threads is not None and threads < 0:  # torch and ONNX Runtime refuse it with a traceback
            raise ClvitError(f"threads {threads}: must be 1 or more (0 or none: the default)")
        if streams < 1:
            raise ClvitError(f"streams {streams}: must be 1 or more")
        if streams > 1 and runtime != "openvino":
            raise ClvitError(f"streams {streams}: several frames in the model at once need --runtime openvino")
        if size is not None:
            from .export import MODEL_SIDES_PX

            low, high = MODEL_SIDES_PX
            if not all(low <= side <= high for side in size):  # past that: no gain, or out of memory
                raise ClvitError(f"input size {size[0]}x{size[1]}: each side must be {low} to {high} px")
        if runtime != "openvino" and path.suffix == ".xml":
            raise ClvitError(f"{path}: an OpenVINO IR runs with --runtime openvino")
        if size is not None and path.suffix in (".onnx", ".xml"):  # refused before seconds of compiling
            _at_size(_exported_meta(path), path, size)
        if runtime == "openvino":
            predictor = cls._openvino(path, precision, threads, streams, size)
        elif runtime == "onnx":
            from .export import load_onnx  # ONNX Runtime session with the checkpoint's metadata

            if path.suffix == ".onnx":
                runner = load_onnx(path, threads=threads, spin=spin)
            else:
                with _exported_onnx(path, size) as onnx_path:
                    runner = load_onnx(onnx_path, threads=threads, spin=spin)
            predictor = cls(runner.run, runner.meta, "onnx")
        else:
            import torch

            if threads:
                torch.set_num_threads(threads)
            model, meta = load_model(path, device=device)
            predictor = cls.from_model(model, meta)
        predictor.meta = _at_size(predictor.meta, path, size)  # the size frames are resized to
        return predictor

    @classmethod
    def _openvino(cls, path: Path, precision: str, threads: int | None, streams: int, size) -> Predictor:
        from . import openvino_ir

        if path.suffix == ".xml":
            runner = openvino_ir.load_openvino(path, precision, threads, streams)
        elif path.suffix == ".onnx":
            from .export import read_onnx_meta

            runner = openvino_ir.compile_ir(
                openvino_ir.onnx_to_openvino(path), read_onnx_meta(path), path, precision, threads, streams
            )
        else:
            with _exported_onnx(path, size) as onnx_path:
                ov_model = openvino_ir.onnx_to_openvino(onnx_path)
            runner = openvino_ir.compile_ir(ov_model, read_meta(path), path, precision, threads, streams)
        predictor = cls(runner.run, runner.meta, "openvino")
        predictor.precision, predictor.streams, predictor._openvino = runner.precision, streams, runner
        return predictor

    @property
    def input_size_text(self) -> str:
        """'WxH': the size frames are resized to before the model (what summaries report)."""
        return f"{self.meta.width}x{self.meta.height}"

    def preprocess(self, frame: np.ndarray) -> np.ndarray:
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ClvitError(f"expected an RGB uint8 frame (HxWx3), got {frame.dtype} array of shape {frame.shape}")
        return normalise(resize_image(frame, (self.meta.width, self.meta.height)), self.meta.mean, self.meta.std)

    def probabilities(self, frames: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Caveline probability maps (float32 HxW in [0, 1]), one per frame, at frame resolution."""
        if not len(frames):
            return []
        batch = np.stack([self.preprocess(f) for f in frames])
        start = time.perf_counter()
        logits = self._run_logits(batch)
        self.last_latency_ms = (time.perf_counter() - start) * 1000 / len(frames)
        return [probability_at(logit, frame.shape[:2]) for frame, logit in zip(frames, logits, strict=True)]

    def probabilities_stream(self, items: Iterable, image_of: Callable = lambda item: item) -> Iterator[tuple]:
        """(item, probability map of `image_of(item)`) for each of `items`, in their order, with
        up to `streams` frames in the model at once and the next one prepared meanwhile; each
        map is the one `probability` gives.
        `last_latency_ms` is, at each yield, that frame's request from start to done.

        Frame k runs on request k mod N, so collecting request k mod N before starting frame k
        hands the maps back in order; leaving the loop early waits for the requests in flight.
        Without OpenVINO streams (torch, ONNX Runtime) it is `probability` frame by frame."""
        if self.streams == 1:
            for item in items:
                yield item, self.probability(image_of(item))
            return
        compiled, n = self._openvino.compiled, self.streams
        requests = [compiled.create_infer_request() for _ in range(n)]
        done_s = [0.0] * n
        for slot, request in enumerate(requests):
            request.set_callback(lambda slot: done_s.__setitem__(slot, time.perf_counter()), slot)
        in_flight: deque = deque()  # (item, frame size, slot, start) in input order
        try:
            for k, item in enumerate(items):
                image = image_of(item)
                batch = self.preprocess(image)[None]  # while the requests in flight run
                done = self._logits_of(requests, done_s, *in_flight.popleft()) if len(in_flight) == n else None
                slot = k % n  # free now: frame k - n ran on it
                in_flight.append((item, image.shape[:2], slot, time.perf_counter()))
                requests[slot].start_async({0: batch})
                if done is not None:  # resized while the model runs frame k
                    yield done[0], probability_at(*done[1:])
            while in_flight:
                done = self._logits_of(requests, done_s, *in_flight.popleft())
                yield done[0], probability_at(*done[1:])
        finally:  # a request must not outlive its inputs and outputs
            for request in requests:
                with contextlib.suppress(Exception):  # its error, if any, was raised in `_logits_of`
                    request.wait()

    def _logits_of(self, requests, done_s, item, size, slot, start_s) -> tuple:
        """(item, logits, frame size) of the frame on request `slot`, once it is done."""
        request = requests[slot]
        try:
            request.wait()
        except Exception as e:
            raise ClvitError(
                f"{self._openvino.path}: OpenVINO could not run this input ({str(e).splitlines()[0]})"
            ) from None
        self.last_latency_ms = (done_s[slot] - start_s) * 1000
        return item, request.get_output_tensor(0).data[0].copy(), size

    def probability(self, frame: np.ndarray) -> np.ndarray:
        return self.probabilities([frame])[0]

    def mask(self, frame: np.ndarray) -> np.ndarray:
        """Binary caveline mask (uint8 {0, 1}) at the frame's resolution."""
        return (self.probability(frame) > self.meta.threshold).astype(np.uint8)


def probability_at(logit: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A (1, h, w) logit map -> the caveline probability (float32) at `size` = (height, width)."""
    return sigmoid(resize_logits(np.ascontiguousarray(logit[0], np.float32), size))
