"""OpenVINO: IR export (fp32 or int8) and the runner behind `Predictor(runtime="openvino")`.

    >>> from clvit.openvino_ir import export_openvino, load_openvino
    >>> export_openvino(model, "light.xml", size=(960, 540), meta=meta)            # doctest: +SKIP
    >>> logits = load_openvino("light.xml", precision="bf16").run(batch_nchw)      # doctest: +SKIP

Why OpenVINO next to ONNX Runtime: on CPUs with AMX and VNNI matrix units, OpenVINO runs
convolutions and matrix products in bf16 (AMX) or int8 (VNNI/AMX), which ONNX Runtime's CPU
provider leaves unused for these models.

Precision, `fp32 | bf16 | int8 | auto`:

1. `fp32` and `bf16` run the same fp32 IR; bf16 is OpenVINO's inference-precision hint, so
   matrix work runs in bf16 where the CPU has it (AMX, AVX512-BF16) and falls back to fp32
   with a message where it does not.
2. `int8` needs an IR quantised by NNCF (`clvit export --format openvino --int8 --calibrate
   DIR`): post-training quantisation calibrated on the user's own frames, or with `--qat`
   quantisation-aware fine-tuning on them (clvit.train.qat) where PTQ costs accuracy. Either
   is kept only if it passes the same accuracy check against fp32. The quantised IR records
   it in its metadata; layers left unquantised run in bf16 where available.
3. `auto`: int8 for a quantised IR (its accuracy was checked when it was made), else bf16
   where the CPU supports it, else fp32.

The IR (`model.xml` + `model.bin`) carries the checkpoint's ModelMeta as JSON in its runtime
info under "clvit", so `--weights model.xml` is all a command needs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import sys
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .checkpoint import META_KEY, ModelMeta, meta_from_header
from .errors import ClvitError

if TYPE_CHECKING:
    from .train.qat import QatParams

PRECISIONS = ("auto", "fp32", "bf16", "int8")
_HINT = {"fp32": "f32", "bf16": "bf16"}


def _core():
    try:
        import openvino as ov
    except ImportError:
        raise ClvitError("runtime openvino needs the openvino package (pip install openvino)") from None
    return ov, ov.Core()


@functools.cache  # the CPU does not change while we run; OpenVINO's Core is not free to make
def cpu_features() -> dict:
    """The CPU's matrix features that decide which precisions pay: from /proc/cpuinfo (Linux)
    and OpenVINO's own capability list where it is installed."""
    flags: set[str] = set()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    features = {
        "avx2": "avx2" in flags,
        "avx512": "avx512f" in flags,
        "vnni": bool({"avx512_vnni", "avx_vnni"} & flags),
        "amx": bool({"amx_bf16", "amx_int8"} & flags),
        "bf16": bool({"avx512_bf16", "amx_bf16"} & flags),
    }
    with contextlib.suppress(Exception):
        _, core = _core()
        capabilities = core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")
        features["bf16"] = "BF16" in capabilities
        features["int8"] = "INT8" in capabilities
    return features


def resolve_precision(
    requested: str, quantised: bool, features: dict | None = None, warn=lambda message: print(message, file=sys.stderr)
) -> str:
    """The precision a run uses for `requested` (see the module docstring); says so on stderr
    when it has to fall back."""
    if requested not in PRECISIONS:
        raise ClvitError(f"precision {requested!r}: choose one of {', '.join(PRECISIONS)}")
    features = cpu_features() if features is None else features
    if requested == "int8" and not quantised:
        raise ClvitError(
            "precision int8 needs a quantised OpenVINO IR: make one with "
            "'clvit export --format openvino --int8 --calibrate DIR'"
        )
    if requested == "auto":
        return "int8" if quantised else ("bf16" if features.get("bf16") else "fp32")
    if requested == "bf16" and not features.get("bf16"):
        warn("note: this CPU has no bf16 (AMX or AVX512-BF16): running OpenVINO in fp32")
        return "fp32"
    return requested


# --- export ------------------------------------------------------------------------------


def onnx_to_openvino(onnx_path: str | os.PathLike):
    """An ov.Model read from an ONNX file written by clvit.export.export_onnx."""
    _, core = _core()
    return core.read_model(str(onnx_path))


def quantise_int8(ov_model, calibration: Sequence[np.ndarray]):
    """Post-training int8 quantisation (NNCF) calibrated on normalised (1,3,H,W) float32 frames."""
    from .train.qat import nncf_module

    nncf = nncf_module()
    if not len(calibration):
        raise ClvitError("int8 quantisation needs calibration frames (none given)")
    dataset = nncf.Dataset(list(calibration))
    with contextlib.redirect_stdout(sys.stderr):  # NNCF's progress bars are not our output
        # bias correction is off: NNCF's fast variant fails on the refiner's per-image conv
        advanced = nncf.AdvancedQuantizationParameters(disable_bias_correction=True)
        return nncf.quantize(
            ov_model,
            dataset,
            subset_size=len(calibration),
            preset=nncf.QuantizationPreset.MIXED,
            advanced_parameters=advanced,
        )


def save_ir(ov_model, path: str | os.PathLike, meta: ModelMeta) -> Path:
    """Write `path` (.xml) and its .bin with `meta` in the runtime info. Both are written under
    a temporary folder beside them and renamed, the .bin first, so a killed export never leaves
    an .xml that points at a half-written .bin."""
    ov, _ = _core()
    path = Path(path)
    if path.suffix != ".xml":
        raise ClvitError(f"{path}: an OpenVINO IR is written as NAME.xml (+ NAME.bin)")
    if not path.parent.is_dir():
        raise ClvitError(f"{path.parent}: output folder does not exist")
    ov_model.set_rt_info(meta.to_json(), [META_KEY])
    with tempfile.TemporaryDirectory(prefix=f".{path.stem}.", dir=path.parent) as tmp:
        tmp_xml = Path(tmp) / path.name
        try:
            ov.save_model(ov_model, str(tmp_xml), compress_to_fp16=False)
        except Exception as e:
            raise ClvitError(f"{path}: OpenVINO could not write the IR ({str(e).splitlines()[0]})") from None
        os.replace(tmp_xml.with_suffix(".bin"), path.with_suffix(".bin"))
        os.replace(tmp_xml, path)
    return path


def export_openvino(
    model,
    path: str | os.PathLike,
    size: tuple[int, int] = (960, 540),
    meta: ModelMeta | None = None,
    calibration: Sequence[np.ndarray] | None = None,
) -> Path:
    """Export `model` to an OpenVINO IR at `size` = (width, height), through the same ONNX graph
    `clvit export` writes; with `calibration` frames (normalised NCHW float32), quantised to int8."""
    from .export import export_onnx, read_onnx_meta

    with tempfile.TemporaryDirectory(prefix="clvit-openvino-") as tmp:
        onnx_path = export_onnx(model, Path(tmp) / "model.onnx", size=size, meta=meta)
        meta = read_onnx_meta(onnx_path)  # width/height set to `size`, as the ONNX runner uses
        ov_model = onnx_to_openvino(onnx_path)
    precision = "fp32"
    if calibration is not None:
        ov_model, precision = quantise_int8(ov_model, calibration), "int8"
    meta = dataclasses.replace(meta, extra={**meta.extra, "openvino": {"precision": precision}})
    return save_ir(ov_model, path, meta)


def export_quantised_torch(qmodel, path: str | os.PathLike, size: tuple[int, int], meta: ModelMeta) -> Path:
    """Write an NNCF fake-quantised PyTorch model (clvit.train.qat) as an int8 IR at `size` =
    (width, height): OpenVINO traces it, and each fake-quantise op becomes a FakeQuantize node."""
    import torch

    ov, _ = _core()
    example = torch.zeros(1, 3, size[1], size[0])
    with warnings.catch_warnings(), contextlib.redirect_stdout(sys.stderr):
        warnings.simplefilter("ignore")  # tracer warnings about shapes read as constants: the size is fixed
        try:
            # a fixed shape, like the ONNX export's: batch 1 at `size`
            ov_model = ov.convert_model(qmodel, example_input=example, input=[tuple(example.shape)])
        except Exception as e:
            first_line = str(e).splitlines()[0]
            raise ClvitError(f"{path}: OpenVINO could not convert the quantised model ({first_line})") from None
    extra = {**meta.extra, "openvino": {"precision": "int8"}}
    return save_ir(ov_model, path, dataclasses.replace(meta, width=size[0], height=size[1], extra=extra))


# --- run ---------------------------------------------------------------------------------


def read_ir_meta(path: str | os.PathLike) -> ModelMeta:
    """The ModelMeta stored in an IR written by `save_ir`."""
    return _read_ir(Path(path))[1]


def _read_ir(path: Path):
    _, core = _core()
    path = Path(path)
    if not path.is_file():
        raise ClvitError(f"{path}: no such OpenVINO IR file")
    if not path.with_suffix(".bin").is_file():
        raise ClvitError(f"{path}: its weights file {path.with_suffix('.bin').name} is missing")
    try:
        ov_model = core.read_model(str(path))
    except Exception as e:
        raise ClvitError(f"{path}: not a readable OpenVINO IR ({str(e).splitlines()[0]})") from None
    header = {}
    if ov_model.has_rt_info([META_KEY]):
        header[META_KEY] = ov_model.get_rt_info([META_KEY]).astype(str)
    return ov_model, meta_from_header(header, path, "not exported by 'clvit export --format openvino'")


def is_quantised(meta: ModelMeta) -> bool:
    return meta.extra.get("openvino", {}).get("precision") == "int8"


class OpenVinoRunner:
    """A compiled OpenVINO model (CPU, latency hint) that maps a normalised float32 batch to logits."""

    def __init__(self, compiled, meta: ModelMeta, path: Path, precision: str):
        self.compiled = compiled
        self.request = compiled.create_infer_request()
        self.meta = meta
        self.path = path
        self.precision = precision

    def run(self, batch_nchw: np.ndarray) -> np.ndarray:
        batch_nchw = np.ascontiguousarray(batch_nchw, dtype=np.float32)
        if len(batch_nchw) > 1:  # the IR takes one frame, like the ONNX export it came from
            return np.concatenate([self.run(b[None]) for b in batch_nchw])
        try:
            return self.request.infer({0: batch_nchw})[self.compiled.output(0)].copy()
        except Exception as e:
            raise ClvitError(
                f"{self.path}: OpenVINO could not run this input {tuple(batch_nchw.shape)} ({str(e).splitlines()[0]})"
            ) from None


def compile_cache_dir() -> Path | None:
    """Where OpenVINO keeps compiled models, so that the next compile of the same model with the
    same settings loads the result instead (OpenVINO's model cache, keyed by model, settings,
    CPU and version): $CLVIT_OPENVINO_CACHE, else clvit/openvino under $XDG_CACHE_HOME
    (~/.cache). An empty $CLVIT_OPENVINO_CACHE, or a folder that cannot be made or written,
    means none."""
    text = os.environ.get("CLVIT_OPENVINO_CACHE")
    if text is None:
        from .io import cache_dir

        text = str(cache_dir() / "openvino")
    if not text:
        return None
    try:
        Path(text).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return Path(text) if os.access(text, os.W_OK) else None


def compile_ir(
    ov_model, meta: ModelMeta, path: Path, precision: str = "auto", threads: int | None = None, streams: int = 1
) -> OpenVinoRunner:
    """`streams` > 1: that many requests can run at once, the threads shared out among them
    (no latency hint), for callers that keep several frames in flight (clvit.inference)."""
    _, core = _core()
    precision = resolve_precision(precision, is_quantised(meta))
    # int8 IRs keep their quantised layers in int8; the rest runs in bf16 where the CPU has it
    hint = _HINT.get(precision) or ("bf16" if cpu_features().get("bf16") else "f32")
    config = {"INFERENCE_PRECISION_HINT": hint}
    config.update({"NUM_STREAMS": int(streams)} if streams > 1 else {"PERFORMANCE_HINT": "LATENCY"})
    if threads:
        config["INFERENCE_NUM_THREADS"] = int(threads)
    cache = compile_cache_dir()
    if cache is not None:  # compiling is a large part of every start-up
        # one folder per setting: OpenVINO's key leaves the precision hint out, and a bf16
        # compile that found the f32 blob of the same model gave NaN
        setting = f"{hint}-{threads or 'auto'}-threads" + (f"-{streams}-streams" if streams > 1 else "")
        config["CACHE_DIR"] = str(cache / setting)
    try:
        compiled = core.compile_model(ov_model, "CPU", config)
    except Exception as e:
        raise ClvitError(f"{path}: OpenVINO cannot compile it ({str(e).splitlines()[0]})") from None
    return OpenVinoRunner(compiled, meta, path, precision)


def load_openvino(
    path: str | os.PathLike, precision: str = "auto", threads: int | None = None, streams: int = 1
) -> OpenVinoRunner:
    """A runner for an IR written by `export_openvino` (.xml with its .bin beside it)."""
    path = Path(path)
    ov_model, meta = _read_ir(path)
    return compile_ir(ov_model, meta, path, precision, threads, streams)


# --- the checked int8 export behind `clvit export --format openvino --int8` ----------------

MAX_CALIBRATION_FRAMES = 300


def calibration_frames(
    folder: str | os.PathLike, meta: ModelMeta, size: tuple[int, int], limit: int = 100
) -> list[np.ndarray]:
    """Normalised (1,3,H,W) float32 inputs from the images in `folder` (or in its
    `<site>/images/` folders), evenly spread over them, at most `limit`."""
    from .data.frames import normalise, resize_image
    from .io import list_images, read_image

    folder = Path(folder)
    if not folder.is_dir():
        raise ClvitError(f"{folder}: calibration folder does not exist")
    images = list_images(folder) or sorted(
        p for site in sorted(folder.iterdir()) if (site / "images").is_dir() for p in list_images(site / "images")
    )
    if not images:
        raise ClvitError(f"{folder}: no images to calibrate on (expected frames, or ROOT/<site>/images/)")
    limit = max(1, min(limit, MAX_CALIBRATION_FRAMES))
    picked = [images[round(i * (len(images) - 1) / max(1, limit - 1))] for i in range(min(limit, len(images)))]
    return [normalise(resize_image(read_image(p), size), meta.mean, meta.std)[None] for p in picked]


def export_int8_checked(
    weights: str | os.PathLike,
    out: str | os.PathLike,
    size: tuple[int, int] | None,
    calibrate: str | os.PathLike,
    check_data: str | os.PathLike | None,
    check_sites: list[str] | None,
    frames: int = 100,
    max_iou_drop: float = 0.01,
    threads: int | None = None,
    qat: QatParams | None = None,
    log=None,
) -> dict:
    """Quantise a checkpoint to an int8 IR and keep it only if, on the check sites, its IoU is
    at most `max_iou_drop` below the fp32 model's; otherwise nothing is written and the error
    says by how much it fell. Without check data the accuracy is reported as unchecked.

    Post-training quantisation calibrates at the export size; with `qat`, the model is
    fine-tuned quantisation-aware (clvit.train.qat) on the calibration frames at the size the
    checkpoint was trained at, then exported at `size`. `log(step, loss)` follows the fine-tune."""
    from .checkpoint import load_model
    from .data.dataset import find_samples
    from .evaluate import evaluate_predictor
    from .inference import Predictor

    weights = Path(weights)
    if weights.suffix.lower() != ".safetensors":
        raise ClvitError(f"{weights}: int8 quantises a clvit checkpoint (.safetensors), not an exported model")
    model, meta = load_model(weights)
    size = size or (meta.width, meta.height)
    train_size = (meta.width, meta.height)
    calibration = calibration_frames(calibrate, meta, train_size if qat else size, frames)
    out = Path(out)
    if not out.parent.is_dir():
        raise ClvitError(f"{out.parent}: output folder does not exist")
    samples = find_samples(check_data, check_sites) if check_data else []
    result = {
        "quantisation": "qat" if qat else "ptq",
        "calibration_frames": len(calibration),
        "check_sites": check_sites or [],
        "fp32_iou": None,
        "int8_iou": None,
    }
    with tempfile.TemporaryDirectory(prefix=f".{out.stem}.", dir=out.parent) as tmp:
        if qat is None:
            candidate = export_openvino(model, Path(tmp) / out.name, size, meta, calibration=calibration)
        else:
            from .train.qat import fine_tune_quantised

            result.update(qat_steps=qat.steps, qat_lr=qat.lr)
            quantised = fine_tune_quantised(model, calibration, qat, log=log)
            candidate = export_quantised_torch(quantised, Path(tmp) / out.name, size, meta)
        if samples:
            fp32 = Predictor.from_model(model, dataclasses.replace(meta, width=size[0], height=size[1]))
            int8 = Predictor.from_weights(candidate, runtime="openvino", precision="int8", threads=threads)
            result["fp32_iou"] = round(evaluate_predictor(fp32, samples)["iou"], 4)
            result["int8_iou"] = round(evaluate_predictor(int8, samples)["iou"], 4)
            drop = result["fp32_iou"] - result["int8_iou"]
            if drop > max_iou_drop:
                remedy = (
                    "fine-tune longer (--qat-steps) on more of your own frames, or use bf16"
                    if qat
                    else "fine-tune quantisation-aware (--qat), calibrate on more of your own frames, or use bf16"
                )
                raise ClvitError(
                    f"{out}: int8 ({result['quantisation']}) falls {100 * drop:.1f} IoU points below fp32 on "
                    f"{','.join(check_sites or [])} (allowed {100 * max_iou_drop:.1f}); nothing written: {remedy}"
                )
        os.replace(candidate.with_suffix(".bin"), out.with_suffix(".bin"))
        os.replace(candidate, out)
    return result
