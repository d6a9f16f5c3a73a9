"""Frames to the model and its logits back, without torch: hand-computed values and a
brute-force bilinear reference; an exported model runs in a process that never imports torch."""

import itertools
import math
import subprocess
import sys
import warnings

import numpy as np
import pytest

from clvit.data.frames import normalise, resize_logits, sigmoid


def bilinear_reference(x: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Pixel-centre-aligned bilinear resampling, point by point in float64: output pixel (i, j)
    samples the input at ((i + 0.5) * h / H - 0.5, (j + 0.5) * w / W - 0.5), clamped to the
    edge pixels."""
    h, w = x.shape
    H, W = size
    out = np.empty(size)
    for i, j in itertools.product(range(H), range(W)):
        y = min(max((i + 0.5) * h / H - 0.5, 0.0), h - 1)
        v = min(max((j + 0.5) * w / W - 0.5, 0.0), w - 1)
        y0, v0 = int(y), int(v)
        y1, v1 = min(y0 + 1, h - 1), min(v0 + 1, w - 1)
        fy, fv = y - y0, v - v0
        out[i, j] = (1 - fy) * ((1 - fv) * x[y0, v0] + fv * x[y0, v1]) + fy * ((1 - fv) * x[y1, v0] + fv * x[y1, v1])
    return out


@pytest.mark.parametrize(
    "shape,size", [((6, 10), (18, 30)), ((9, 16), (20, 35)), ((20, 30), (7, 11)), ((5, 5), (5, 12))]
)
def test_logits_resize_is_pixel_centre_bilinear(shape, size):
    x = np.random.default_rng(sum(shape)).uniform(-10, 10, shape).astype(np.float32)
    got = resize_logits(x, size)
    assert got.shape == size and got.dtype == np.float32
    assert np.abs(got - bilinear_reference(x.astype(np.float64), size)).max() < 1e-3


def test_logits_at_their_own_size_are_unchanged():
    x = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert resize_logits(x, (3, 4)) is x


def test_sigmoid_by_hand_and_without_overflow():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow in exp would warn
        got = sigmoid(np.array([0.0, math.log(3.0), -math.log(3.0), 1000.0, -1000.0], np.float32))
    assert got.dtype == np.float32
    assert np.allclose(got, [0.5, 0.75, 0.25, 1.0, 0.0], atol=1e-6)


def test_normalise_by_hand():
    image = np.zeros((2, 3, 3), np.uint8)
    image[1, 2] = (255, 0, 51)
    x = normalise(image, mean=(0.5, 0.25, 0.0), std=(0.5, 0.25, 0.1))
    assert x.shape == (3, 2, 3) and x.dtype == np.float32
    assert np.allclose(x[:, 1, 2], [(1 - 0.5) / 0.5, (0 - 0.25) / 0.25, (0.2 - 0.0) / 0.1])
    assert np.allclose(x[:, 0, 0], [-1.0, -1.0, 0.0])


@pytest.mark.parametrize("runtime", ["onnx", "openvino"])
def test_an_exported_model_runs_without_importing_torch(tiny_checkpoint, tmp_path, runtime):
    from clvit.cli import main

    onnx_path = tmp_path / "tiny.onnx"
    assert main(["export", "--weights", str(tiny_checkpoint), "--out", str(onnx_path), "--size", "96x64"]) == 0
    script = (
        "import sys, numpy as np\n"
        "from clvit.inference import Predictor\n"
        f"p = Predictor.from_weights({str(onnx_path)!r}, runtime={runtime!r}, threads=1)\n"
        "probability = p.probability(np.full((90, 150, 3), 200, np.uint8))\n"
        "print(probability.shape, 'torch' in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["(90,", "150)", "False"]


def test_normalise_table_is_the_formula_for_every_value():
    image = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    direct = (image.transpose(2, 0, 1).astype(np.float32) / np.float32(255) - np.float32(mean)[:, None, None]) / (
        np.float32(std)[:, None, None]
    )
    assert np.array_equal(normalise(image, mean, std), direct)
