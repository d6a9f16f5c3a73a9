"""Property-based fuzzing of every reader of outside files: each generated input ends in a
result or one ClvitError, never another exception, within a time bound (hypothesis' deadline)
and a memory bound (nothing decoded is larger than clvit.io.MAX_IMAGE_PIXELS allows).

Two profiles: "fast" (the default, part of `make test`, well under a minute in all) and "long"
(`make fuzz`, i.e. HYPOTHESIS_PROFILE=long pytest -m fuzz): many more examples of the same properties. The inputs that
once broke these readers are kept as explicit @example cases, made here, so no outside file is
needed.
"""

from __future__ import annotations

import functools
import json
import math
import os
import struct
import zlib

import cv2
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from clvit.errors import ClvitError

settings.register_profile(
    "fast",
    max_examples=40,
    deadline=5000,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
settings.register_profile(
    "long",
    max_examples=2000,
    deadline=5000,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "fast"))
pytestmark = pytest.mark.fuzz


def result_or_clvit_error(read, *args):
    """read(*args), or None when it raised ClvitError (any other exception fails the test)."""
    try:
        return read(*args)
    except ClvitError as e:
        assert str(e) and "\n" not in str(e), repr(str(e))
        return None


# --- images and masks -------------------------------------------------------------------------


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def forged_png(width: int, height: int, depth: int = 8, colour: int = 0, body: bytes = b"") -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(body)) + _chunk(b"IEND", b"")


def _encoded(suffix: str, channels: int) -> bytes:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (12, 16, channels) if channels > 1 else (12, 16), dtype=np.uint8)
    return cv2.imencode(suffix, image)[1].tobytes()


SEEDS = [_encoded(suffix, channels) for suffix in (".png", ".jpg", ".bmp", ".tiff") for channels in (1, 3)]
SEEDS.append(_encoded(".png", 4))


@st.composite
def damaged_images(draw):
    """A valid small image file, then truncated, bit-flipped, spliced or given a forged header."""
    data = bytearray(draw(st.sampled_from(SEEDS)))
    for _ in range(draw(st.integers(0, 4))):
        kind = draw(st.sampled_from(["truncate", "flip", "insert", "delete"]))
        at = draw(st.integers(0, max(0, len(data) - 1)))
        if kind == "truncate":
            del data[at:]
        elif kind == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif kind == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif data:
            del data[at : at + draw(st.integers(1, 16))]
    return bytes(data)


forged_pngs = st.builds(
    forged_png,
    st.integers(0, 2**31 - 1),
    st.integers(0, 2**31 - 1),
    st.sampled_from([1, 2, 4, 8, 16]),
    st.sampled_from([0, 2, 3, 4, 6]),
    st.binary(max_size=64),
)


@given(data=st.one_of(damaged_images(), forged_pngs, st.binary(max_size=256)))
@example(data=forged_png(100_000, 100_000))  # a decompression bomb of 80 bytes
@example(data=forged_png(20_000, 20_000, colour=3))  # the same as a palette PNG
@example(data=forged_png(0, 0))
@example(data=b"")
def test_image_and_mask_readers(tmp_path_factory, data):
    from clvit.io import MAX_IMAGE_PIXELS, image_size, read_grey, read_image, read_mask

    path = tmp_path_factory.mktemp("img") / "x.png"
    path.write_bytes(data)
    image = result_or_clvit_error(read_image, path)
    if image is not None:
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
        assert image.shape[0] * image.shape[1] <= MAX_IMAGE_PIXELS
    mask = result_or_clvit_error(read_mask, path)
    if mask is not None:
        assert mask.dtype == np.uint8 and mask.ndim == 2 and set(np.unique(mask)) <= {0, 1}
        assert mask.size <= MAX_IMAGE_PIXELS
    result_or_clvit_error(read_grey, path)
    size = result_or_clvit_error(image_size, path)
    if size is not None:
        assert size[0] >= 1 and size[1] >= 1 and size[0] * size[1] <= MAX_IMAGE_PIXELS


# --- safetensors headers and clvit metadata -------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=True) | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
GOOD_META = {
    "model": "clvit-light",
    "width": 64,
    "height": 64,
    "mean": [0.5, 0.5, 0.5],
    "std": [0.25, 0.25, 0.25],
    "threshold": 0.5,
    "version": "0",
    "model_kwargs": {"decoder_features": 32, "n_maps": 8},
    "extra": {},
}
KWARG_NAMES = [
    "n_maps",
    "decoder_features",
    "n_queries",
    "embed_dim",
    "patch_px",
    "token_pool",
    "half_res_conv",
    "no_such_argument",
]


@st.composite
def metadata_texts(draw):
    meta = dict(GOOD_META)
    for key in draw(st.lists(st.sampled_from(sorted(GOOD_META)), max_size=3, unique=True)):
        meta[key] = draw(json_values)
    if draw(st.booleans()):
        meta["model_kwargs"] = draw(
            st.dictionaries(
                st.sampled_from(KWARG_NAMES), st.integers(-4, 2**31) | st.booleans() | st.floats(0, 100), max_size=3
            )
        )
    text = json.dumps(meta)
    if draw(st.booleans()):
        text = text[: draw(st.integers(0, len(text)))]
    return text


@settings(max_examples=max(10, settings.default.max_examples // 2), deadline=20_000)
@given(text=metadata_texts())
@example(text=json.dumps({**GOOD_META, "model_kwargs": {"n_maps": 200_000_000}}))
@example(text=json.dumps({**GOOD_META, "std": [0, 0, 0]}))
@example(text="[" * 100_000)
def test_checkpoint_metadata(tmp_path_factory, text):
    import torch
    from safetensors.torch import save_file

    from clvit.checkpoint import MAX_SIZE_PX, META_KEY, check_model, read_meta

    path = tmp_path_factory.mktemp("ckpt") / "m.safetensors"
    save_file({"x": torch.zeros(1)}, path, metadata={META_KEY: text})
    meta = result_or_clvit_error(read_meta, path)
    if meta is not None:
        assert 16 <= meta.width <= MAX_SIZE_PX and 16 <= meta.height <= MAX_SIZE_PX
        assert 0 < meta.threshold < 1 and len(meta.mean) == 3 and min(meta.std) > 0
        if meta.model == "clvit-light":  # what load_model does before it allocates
            result_or_clvit_error(check_model, meta.model, meta.model_kwargs, (64, 64), str(path))


@given(header=json_values, declared=st.integers(0, 2**64 - 1), tail=st.binary(max_size=64))
@example(header={"x": {"dtype": "F32", "shape": [2**40], "data_offsets": [0, 4]}}, declared=-1, tail=b"\0" * 4)
def test_safetensors_headers(tmp_path_factory, header, declared, tail):
    from clvit.checkpoint import read_meta, read_safetensors

    body = json.dumps(header).encode()
    length = len(body) if declared in (-1, 0) or declared % 2 else declared
    path = tmp_path_factory.mktemp("st") / "h.safetensors"
    path.write_bytes(struct.pack("<Q", length) + body + tail)
    result_or_clvit_error(read_safetensors, path)
    result_or_clvit_error(read_meta, path)


# --- ONNX metadata ------------------------------------------------------------------------------


def _tiny_onnx(metadata: str | None) -> bytes:
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", ["image"], ["logits"])],
        "g",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 8, 8])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 3, 8, 8])],
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    if metadata is not None:
        helper.set_model_props(proto, {"clvit": metadata})
    return proto.SerializeToString()


@given(text=st.one_of(metadata_texts(), st.text(max_size=64)), damage=st.lists(st.integers(0, 10_000), max_size=3))
def test_onnx_metadata(tmp_path_factory, text, damage):
    from clvit.export import read_onnx_meta

    data = bytearray(_tiny_onnx(text))
    for at in damage:
        data[at % len(data)] ^= 0xFF
    path = tmp_path_factory.mktemp("onnx") / "m.onnx"
    path.write_bytes(bytes(data))
    result_or_clvit_error(read_onnx_meta, path)


# --- YAML configs -------------------------------------------------------------------------------

CONFIG_KEYS = [
    "model",
    "data",
    "train_sites",
    "val_site",
    "size",
    "epochs",
    "lr",
    "seed",
    "model_kwargs",
    "weight_decay",
    "threshold",
    "batch",
    "unknown_key",
]


@st.composite
def config_texts(draw):
    import yaml

    values = draw(st.dictionaries(st.sampled_from(CONFIG_KEYS), json_values, max_size=5))
    text = (
        yaml.safe_dump(values)
        if draw(st.booleans())
        else json.dumps(values, allow_nan=False)
        if not _has_nan(values)
        else "{}"
    )
    if draw(st.booleans()):  # a YAML construct or plain noise spliced in
        at = draw(st.integers(0, len(text)))
        piece = draw(
            st.sampled_from(
                ["&a [1, 2]", "*a", "!!python/object:os.system", "{", "- ", ": :", "\t", "\ufeff", "&a [*a]", "? x"]
            )
            | st.text(max_size=8)
        )
        text = text[:at] + piece + text[at:]
    return text


def _has_nan(value) -> bool:
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, list):
        return any(_has_nan(v) for v in value)
    if isinstance(value, dict):
        return any(_has_nan(v) for v in value.values())
    return False


def _billion_laughs() -> str:
    lines = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 10)]
    return "model_kwargs:\n  " + "\n  ".join(lines) + "\n"


@given(text=config_texts())
@example(text=_billion_laughs())
@example(text="model_kwargs: &a {n: *a}\n")
@example(text="size: [30000, 30000]\n")
def test_yaml_configs(tmp_path_factory, text):
    from clvit.train.config import load_config

    path = tmp_path_factory.mktemp("cfg") / "c.yaml"
    path.write_text(text, encoding="utf-8")
    values = result_or_clvit_error(load_config, path)
    if values is not None:
        assert isinstance(values, dict)


# --- ROS bag messages ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ros2_types():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE).types


ENCODINGS = [
    "rgb8",
    "bgr8",
    "rgba8",
    "bgra8",
    "mono8",
    "8UC1",
    "8UC3",
    "mono16",
    "16UC1",
    "bayer_rggb8",
    "bayer_bggr8",
    "bayer_gbrg8",
    "bayer_grbg8",
    "yuv422",
    "32FC1",
    "",
]


@given(
    encoding=st.sampled_from(ENCODINGS),
    width=st.integers(0, 2**32 - 1) | st.integers(0, 40),
    height=st.integers(0, 2**32 - 1) | st.integers(0, 40),
    step=st.integers(0, 2**32 - 1) | st.integers(0, 200),
    data=st.binary(max_size=4096),
    big_endian=st.integers(0, 1),
)
@example(encoding="rgb8", width=0, height=0, step=0, data=b"", big_endian=0)
@example(encoding="mono16", width=4, height=4, step=8, data=b"\0" * 10, big_endian=0)
def test_raw_image_messages(ros2_types, encoding, width, height, step, data, big_endian):
    from clvit.bags import image_message_to_rgb

    header = ros2_types["std_msgs/msg/Header"](
        stamp=ros2_types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="cam"
    )
    msg = ros2_types["sensor_msgs/msg/Image"](
        header=header,
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=big_endian,
        step=step,
        data=np.frombuffer(data, np.uint8),
    )
    image = result_or_clvit_error(image_message_to_rgb, msg)
    if image is not None:
        assert image.shape == (height, width, 3) and image.dtype == np.uint8


@given(data=st.one_of(damaged_images(), forged_pngs, st.binary(max_size=128)), fmt=st.sampled_from(["png", "jpeg", ""]))
def test_compressed_image_messages(ros2_types, data, fmt):
    from clvit.bags import image_message_to_rgb

    header = ros2_types["std_msgs/msg/Header"](
        stamp=ros2_types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="cam"
    )
    msg = ros2_types["sensor_msgs/msg/CompressedImage"](header=header, format=fmt, data=np.frombuffer(data, np.uint8))
    image = result_or_clvit_error(image_message_to_rgb, msg)
    if image is not None:
        assert image.ndim == 3 and image.shape[2] == 3


@functools.cache
def small_bag(suffix: str) -> bytes:
    """The bytes of a two-frame ROS 1 bag (.bag) or of a two-frame ROS 2 bag's data file (.db3)."""
    import tempfile
    from pathlib import Path

    from test_detect import write_bag

    frames = [np.full((8, 12, 3), 40 * i, np.uint8) for i in (1, 2)]
    with tempfile.TemporaryDirectory() as folder:
        if suffix == ".bag":
            return write_bag(Path(folder) / "a.bag", frames, ros2=False, compressed=False).read_bytes()
        return next(write_bag(Path(folder) / "b", frames, ros2=True, compressed=True).glob("*.db3")).read_bytes()


@given(
    suffix=st.sampled_from([".bag", ".db3"]),
    damage=st.lists(st.tuples(st.integers(0, 2**20), st.integers(1, 255)), max_size=4),
    cut=st.integers(0, 2**20),
)
@example(suffix=".db3", damage=[], cut=24581)  # cut inside a page: SQLite reports a malformed file mid-read
def test_damaged_bag_files(tmp_path_factory, suffix, damage, cut):
    from clvit.bags import BagSource

    data = bytearray(small_bag(suffix))
    for at, xor in damage:
        data[at % len(data)] ^= xor
    del data[max(16, cut % (len(data) + 1)) :]
    path = tmp_path_factory.mktemp("bag") / f"x{suffix}"
    path.write_bytes(bytes(data))

    def read_all():
        source = BagSource(path)
        try:
            return [frame.image.shape for _, frame in source.frames()]
        finally:
            source.close()

    result_or_clvit_error(read_all)
