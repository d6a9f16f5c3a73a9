"""The camera: defocus and motion blur, exposure, white balance, vignetting, the tone curve, sensor
noise, lens distortion and rolling shutter, interlacing, and JPEG or video-like compression.

Geometric effects (distortion, rolling shutter, interlacing) move pixels, so they move the mask
with them; the metadata's polylines stay those of the undistorted line.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np


@functools.lru_cache(maxsize=2)
def _noise_bank(width: int, height: int) -> np.ndarray:
    """Gaussian sensor noise for frames of this size plus 256 spare rows, made once: drawing 1.5 M normal
    numbers per frame would cost more than the rest of the renderer."""
    rng = np.random.default_rng(0x5EED)
    return rng.standard_normal((height + 256, width, 3), dtype=np.float32)


def camera(f):
    """Blur, tone curve, noise, compression. Returns (JPEG bytes, the decoded RGB uint8 image);
    `f.uncompressed` keeps the BGR uint8 image before compression."""
    if f.look is not None:
        return _broad_camera(f)
    rng = f.rng
    image = cv2.GaussianBlur(f.image, (0, 0), f.blur_sigma_px)
    if rng.random() < 0.12:
        image = _motion_blur(image, max(3, int(rng.uniform(3, 9) * f.scale) | 1), rng.uniform(0, 180))
    np.clip(image, 0.0, 1.0, out=image)
    row = int(rng.integers(0, 257))
    bgr = _sensor(f, cv2.sqrt(image), float(rng.uniform(0.008, 0.03)), row)
    f.jpeg_quality = int(rng.integers(55, 93))
    f.uncompressed = bgr  # what the sensor recorded, before compression (the seen truth compares it)
    return _encode(bgr, f.jpeg_quality)


def _motion_blur(image, length_px: int, angle_deg: float):
    kernel = np.zeros((length_px, length_px), np.float32)
    kernel[length_px // 2, :] = 1.0
    rot = cv2.getRotationMatrix2D(((length_px - 1) / 2, (length_px - 1) / 2), angle_deg, 1.0)
    kernel = cv2.warpAffine(kernel, rot, (length_px, length_px))
    return cv2.filter2D(image, -1, kernel / max(float(kernel.sum()), 1e-6))


def _sensor(f, image, noise_sigma: float, row: int) -> np.ndarray:
    """Sensor noise on the tone-mapped image, then 8-bit BGR. The noise starts at bank row `row`
    (whole rows: a contiguous slice of the bank, no copy)."""
    image = cv2.scaleAdd(_noise_bank(f.w, f.h)[row : row + f.h], noise_sigma, image)
    return cv2.cvtColor(cv2.convertScaleAbs(image, alpha=255.0), cv2.COLOR_RGB2BGR)  # |.|: noise below black folds up


def _encode(bgr, quality: int):
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid array
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _at_half_resolution(image, blur):
    """Apply a wide blur at half resolution: the result is smooth anyway, and it costs a quarter."""
    h, w = image.shape[:2]
    small = cv2.resize(image, (max(8, w // 2), max(8, h // 2)), interpolation=cv2.INTER_AREA)
    return cv2.resize(blur(small), (w, h), interpolation=cv2.INTER_LINEAR)


def _broad_camera(f):
    rng, look, low, w, h = f.rng, f.look, f.low, f.w, f.h
    sigma = f.blur_sigma_px
    if sigma <= 2.0:
        image = cv2.GaussianBlur(f.image, (0, 0), sigma)
    else:
        image = _at_half_resolution(f.image, lambda small: cv2.GaussianBlur(small, (0, 0), sigma / 2))
    if look.motion_blur_px >= 2:
        length, angle = int(look.motion_blur_px), rng.uniform(0, 180)
        if length <= 7:
            image = _motion_blur(image, length | 1, angle)
        else:
            image = _at_half_resolution(image, lambda small: _motion_blur(small, (length // 2) | 1, angle))
    # exposure, white balance and vignetting are one smooth gain per channel
    r2 = ((low.x - w / 2) ** 2 + (low.y - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    gain = (1 - look.vignetting * r2)[..., None] * (look.exposure * np.asarray(look.white_balance, np.float32))
    cv2.multiply(image, low.full(gain.astype(np.float32)), dst=image)
    np.clip(image, 0.0, 1.0, out=image)
    bgr = _sensor(f, cv2.sqrt(image), look.noise_sigma, int(rng.integers(0, 257)))
    if look.distortion_k1 or look.rolling_shutter_px:
        bgr, f.mask = _warp(f, bgr, f.mask)
    if look.interlaced:  # the two fields were exposed at different moments: odd rows shifted
        shift = int(rng.integers(1, max(2, int(6 * f.scale) + 1)))
        for layer in (bgr, f.mask):
            layer[1::2] = np.roll(layer[1::2], shift, axis=1)
    f.jpeg_quality = look.jpeg_quality
    f.uncompressed = bgr  # what the sensor recorded, before compression (the seen truth compares it)
    if look.video_blocks:  # a video codec's coarse pass before the camera's own JPEG
        small = cv2.resize(bgr, (max(8, w // 2), max(8, h // 2)), interpolation=cv2.INTER_AREA)
        _, coarse = _encode(small, int(rng.integers(8, 30)))
        bgr = cv2.cvtColor(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR), cv2.COLOR_RGB2BGR)
    return _encode(bgr, f.jpeg_quality)


def _warp(f, bgr, mask):
    """Radial distortion (1 + k1 r^2 about the centre) and rolling-shutter skew, image and mask alike."""
    low, look, w, h = f.low, f.look, f.w, f.h
    cx, cy = (w - 1) / 2, (h - 1) / 2
    r2 = ((low.x - cx) ** 2 + (low.y - cy) ** 2) / (cx * cx + cy * cy)
    stretch = 1 + look.distortion_k1 * r2
    map_x = cx + (low.x - cx) * stretch + look.rolling_shutter_px * (low.y / h - 0.5)
    map_y = cy + (low.y - cy) * stretch
    map_x, map_y = low.full(map_x.astype(np.float32)), low.full(map_y.astype(np.float32))
    out = cv2.remap(bgr, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out, cv2.remap(mask, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT)
