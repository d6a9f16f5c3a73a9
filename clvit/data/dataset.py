"""Caveline datasets on disk: ROOT/<site>/images/<name>.png|jpg and ROOT/<site>/masks/<name>.png
(0 = background, any non-zero value = caveline)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import ClvitError
from ..io import IMAGE_SUFFIXES, read_image, read_mask
from .augment import training_augmentation

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class Sample:
    image: Path
    mask: Path | None
    site: str
    name: str
    weight: float = 1.0  # weak labels may count for less than hand labels


def find_samples(root: str | Path, sites: list[str] | str, require_masks: bool = True) -> list[Sample]:
    """Every image of the given sites, paired with its mask; checked so training never starts on
    broken data (missing folder, no images, image without mask, mask of another size)."""
    from PIL import Image, UnidentifiedImageError

    root = Path(root)
    if isinstance(sites, str):
        sites = [s for s in sites.split(",") if s]
    if not root.is_dir():
        raise ClvitError(f"{root}: data folder does not exist")
    if not sites:
        raise ClvitError(f"{root}: no sites given")
    samples = []
    for site in sites:
        image_dir, mask_dir = root / site / "images", root / site / "masks"
        if not image_dir.is_dir():
            known = sorted(p.name for p in root.iterdir() if (p / "images").is_dir())
            raise ClvitError(f"{image_dir}: no such folder (sites in {root}: {', '.join(known) or 'none'})")
        images = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise ClvitError(f"{image_dir}: no images (.png or .jpg) in this folder")
        for image in images:
            mask = mask_dir / f"{image.stem}.png"
            if not mask.is_file():
                if require_masks:
                    raise ClvitError(f"{image}: no mask (expected {mask})")
                mask = None
            if mask is not None:
                try:
                    with Image.open(image) as a, Image.open(mask) as b:
                        if a.size != b.size:
                            raise ClvitError(f"{mask}: mask is {b.size[0]}x{b.size[1]} but its image is {a.size[0]}x{a.size[1]}")
                except (UnidentifiedImageError, OSError) as e:
                    raise ClvitError(f"{getattr(e, 'filename', None) or image}: not a readable image") from None
            samples.append(Sample(image, mask, site, image.stem))
    return samples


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


def normalise(image: np.ndarray, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> torch.Tensor:
    """RGB uint8 HxWx3 -> float tensor 3xHxW normalised with the given per-channel statistics."""
    x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255)
    return (x - torch.tensor(mean).view(3, 1, 1)) / torch.tensor(std).view(3, 1, 1)


class CavelineDataset(Dataset):
    """Samples resized to `size` = (width, height); returns dict(image 3xHxW, mask 1xHxW, weight).
    `augment`: False, True (the strong augmentation of clvit.data.augment) or a strength name."""

    def __init__(self, samples: list[Sample], size: tuple[int, int], augment: bool | str = False):
        self.samples = list(samples)
        self.size = size
        strength = "strong" if augment is True else augment
        self.augment = training_augmentation(strength, size) if strength else None

    def __len__(self) -> int:
        return len(self.samples)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The sample's image and {0,1} mask at the dataset size, before augmentation."""
        s = self.samples[i]
        image = read_image(s.image)
        mask = read_mask(s.mask) if s.mask is not None else np.zeros(image.shape[:2], np.uint8)
        if mask.shape != image.shape[:2]:
            raise ClvitError(f"{s.mask}: mask is {mask.shape[1]}x{mask.shape[0]} but its image is {image.shape[1]}x{image.shape[0]}")
        return resize_image(image, self.size), resize_mask(mask, self.size)

    def __getitem__(self, i: int) -> dict:
        image, mask = self.load(i)
        if self.augment is not None:
            out = self.augment(image=image, mask=mask)
            image, mask = out["image"], out["mask"]
        return {
            "image": normalise(image),
            "mask": torch.from_numpy(np.ascontiguousarray(mask)).float().unsqueeze(0),
            "weight": torch.tensor(self.samples[i].weight, dtype=torch.float32),
        }
