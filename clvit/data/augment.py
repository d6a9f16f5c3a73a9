"""Training augmentation: what changes between caves, cameras and dives, so a model learns the
line rather than one look.

Two strengths:

    strong  (the default) geometric: flips, rotation/scale/shift/shear, random scale-and-crop,
            occluding patches; photometric: brightness/contrast, hue/saturation, colour casts
            (RGB shift), gamma, channel shuffle, grey, blur (Gaussian, motion, defocus),
            downscaling, noise (Gaussian, ISO), JPEG compression
    basic   the milder set the paper recipe trains with

Geometric transforms move the mask with the image (nearest neighbour for the mask, so it stays
{0, 1}); an occluding patch clears the mask under it, since a hidden line is not visible caveline.
Photometric transforms leave the mask as it is.

    >>> import numpy as np
    >>> aug = training_augmentation("strong", (64, 48))
    >>> out = aug(image=np.zeros((48, 64, 3), np.uint8), mask=np.zeros((48, 64), np.uint8))
    >>> out["image"].shape, out["mask"].shape
    ((48, 64, 3), (48, 64))
"""

from __future__ import annotations

import os
import warnings

import cv2
import numpy as np

# albumentations asks PyPI for a newer version on import: a network round trip per training run
# (and a stall where there is no network). We pin the version, so the question is moot.
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")

STRENGTHS = ("strong", "basic")


def geometric_transforms(size: tuple[int, int]) -> list:
    """Transforms that move pixels; `size` = (width, height) of the frames (the crop's output)."""
    import albumentations as A

    w, h = size
    return [
        A.HorizontalFlip(p=0.5),
        A.VerticalFlip(p=0.2),
        A.Affine(
            scale=(0.7, 1.4),
            rotate=(-35, 35),
            translate_percent=(-0.1, 0.1),
            shear=(-8, 8),
            interpolation=cv2.INTER_LINEAR,
            mask_interpolation=cv2.INTER_NEAREST,
            border_mode=cv2.BORDER_REFLECT_101,
            p=0.6,
        ),
        A.RandomResizedCrop(
            size=(h, w),
            scale=(0.35, 1.0),
            ratio=(0.8 * w / h, 1.25 * w / h),
            mask_interpolation=cv2.INTER_NEAREST,
            p=0.3,
        ),
        A.CoarseDropout(
            num_holes_range=(1, 3),
            hole_height_range=(0.05, 0.25),
            hole_width_range=(0.05, 0.25),
            fill="random_uniform",
            fill_mask=0,
            p=0.15,
        ),
    ]


def photometric_transforms() -> list:
    """Transforms that change colours only."""
    import albumentations as A

    return [
        A.RandomBrightnessContrast(brightness_limit=0.4, contrast_limit=0.4, p=0.7),
        A.HueSaturationValue(hue_shift_limit=30, sat_shift_limit=50, val_shift_limit=30, p=0.6),
        A.RGBShift(r_shift_limit=40, g_shift_limit=40, b_shift_limit=40, p=0.4),  # water colour casts
        A.RandomGamma(gamma_limit=(50, 200), p=0.4),
        A.OneOf([A.ChannelShuffle(p=1), A.ToGray(p=1)], p=0.2),
        A.OneOf([A.GaussianBlur(blur_limit=(3, 7)), A.MotionBlur(blur_limit=(3, 9)), A.Defocus(radius=(1, 3))], p=0.35),
        A.Downscale(scale_range=(0.4, 0.9), p=0.15),
        A.OneOf([A.GaussNoise(std_range=(0.02, 0.12)), A.ISONoise(intensity=(0.1, 0.6))], p=0.4),
        A.ImageCompression(quality_range=(15, 95), p=0.4),
    ]


def basic_transforms() -> list:
    import albumentations as A

    return [
        A.HorizontalFlip(p=0.5),
        A.VerticalFlip(p=0.2),
        A.Affine(scale=(0.85, 1.2), rotate=(-20, 20), translate_percent=(-0.05, 0.05), p=0.5),
        A.RandomBrightnessContrast(brightness_limit=0.3, contrast_limit=0.3, p=0.6),
        A.HueSaturationValue(hue_shift_limit=20, sat_shift_limit=40, val_shift_limit=20, p=0.6),
        A.RandomGamma(gamma_limit=(70, 150), p=0.3),
        A.OneOf([A.GaussianBlur(blur_limit=(3, 5)), A.MotionBlur(blur_limit=(3, 7))], p=0.3),
        A.GaussNoise(std_range=(0.02, 0.08), p=0.3),
        A.ImageCompression(quality_range=(40, 95), p=0.3),
    ]


def _independent_compose():
    """albumentations' Compose.set_random_seed hands every transform the same seed, so every
    transform draws the same first number and they fire all together or not at all (a frame gets
    either every augmentation or none). This Compose seeds each transform with its own seed."""
    import albumentations as A

    class IndependentCompose(A.Compose):
        def set_random_seed(self, seed):
            super().set_random_seed(seed)
            if seed is None:
                return
            for i, transform in enumerate(self.transforms):
                transform.set_random_seed(int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0]))

    return IndependentCompose


def training_augmentation(strength: str = "strong", size: tuple[int, int] | None = None):
    """The augmentation pipeline of one strength; `size` (width, height) is needed for 'strong'."""
    if strength not in STRENGTHS:
        raise ValueError(f"augmentation {strength!r}: choose one of {', '.join(STRENGTHS)}")
    compose = _independent_compose()
    if strength == "basic":
        return compose(basic_transforms())
    if size is None:
        raise ValueError("strong augmentation needs the frame size (its crop is resized back to it)")
    with warnings.catch_warnings():  # albumentations warns about argument checks it cannot do
        warnings.simplefilter("ignore", UserWarning)
        return compose(geometric_transforms(size) + photometric_transforms())
