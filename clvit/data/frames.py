"""Frames and masks to the model's size and input range: numpy and OpenCV only, so running an
exported model (ONNX Runtime, OpenVINO) never imports torch, which takes seconds to start."""

from __future__ import annotations

import functools

import cv2
import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """RGB uint8 to (width, height): area averaging when shrinking, bilinear when enlarging."""
    w, h = size
    if image.shape[1] == w and image.shape[0] == h:
        return image
    shrink = w < image.shape[1] or h < image.shape[0]
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_mask(mask: np.ndarray, size: tuple[int, int], keep_threshold: float = 0.25) -> np.ndarray:
    """{0,1} mask to (width, height) so thin lines survive: area-average, then keep every pixel
    at least `keep_threshold` covered (a 2 px line shrunk 4x still leaves a 1 px line)."""
    w, h = size
    if mask.shape[1] == w and mask.shape[0] == h:
        return mask
    cover = cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return (cover >= keep_threshold).astype(np.uint8)


def normalise(image: np.ndarray, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> np.ndarray:
    """RGB uint8 HxWx3 -> float32 3xHxW, (value / 255 - mean) / std per channel: looked up in
    a 256-entry table per channel (the same float32 arithmetic, done once per value rather
    than per pixel; a third of the time of computing it per pixel)."""
    table = _normalise_table(tuple(float(m) for m in mean), tuple(float(s) for s in std))
    out = np.empty((3, *image.shape[:2]), np.float32)
    for c in range(3):
        np.take(table[c], image[:, :, c], out=out[c])
    return out


@functools.lru_cache(maxsize=8)
def _normalise_table(mean: tuple, std: tuple) -> np.ndarray:
    values = np.arange(256, dtype=np.float32) / np.float32(255)
    return (values[None, :] - np.asarray(mean, np.float32)[:, None]) / np.asarray(std, np.float32)[:, None]


def resize_logits(logits: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An (h, w) float32 logit map bilinearly resized to `size` = (height, width), pixel centres
    aligned (torch's `interpolate(..., mode="bilinear", align_corners=False)`)."""
    if logits.shape == tuple(size):
        return logits
    return cv2.resize(logits, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)


def sigmoid(x: np.ndarray) -> np.ndarray:
    """1 / (1 + e^-x) without overflow for large |x|."""
    return (0.5 * (1.0 + np.tanh(0.5 * x))).astype(np.float32)
