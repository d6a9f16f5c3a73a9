"""Caveline datasets on disk: ROOT/<site>/images/<name>.png|jpg and ROOT/<site>/masks/<name>.png
(0 = background, any non-zero value = caveline)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import get_args

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import ClvitError, quote_path
from ..io import IMAGE_SUFFIXES, image_size, read_image, read_mask
from ..train.config import UnseenRope  # the choices, defined once where the setting is (torch-free)
from .augment import training_augmentation
from .frames import normalise, resize_image, resize_mask
from .synth.writer import INCOMPLETE_MARKER, read_rope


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
        if (root / site / INCOMPLETE_MARKER).exists():
            raise ClvitError(
                f"{quote_path(root / site)}: an unfinished 'clvit synth' run (killed part-way?); "
                "render it again with the same command"
            )
        images = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise ClvitError(f"{image_dir}: no images (.png or .jpg) in this folder")
        for image in images:
            mask = mask_dir / f"{image.stem}.png"
            if not mask.is_file():
                if require_masks:
                    raise ClvitError(f"{quote_path(image)}: no mask (expected {quote_path(mask)})")
                mask = None
            image_wh = image_size(image)  # headers only: sizes checked before anything is decoded
            if mask is not None:
                mask_wh = image_size(mask, "mask image")
                if mask_wh != image_wh:
                    raise ClvitError(
                        f"{quote_path(mask)}: mask is {mask_wh[0]}x{mask_wh[1]} but its image is "
                        f"{image_wh[0]}x{image_wh[1]}"
                    )
            samples.append(Sample(image, mask, site, image.stem))
    return samples


def check_samples(samples: list[Sample]) -> None:
    """Decode every image and mask once, so a truncated or corrupt file is found before a run
    writes anything (find_samples reads headers only). Pillow is strict where OpenCV is not: a
    JPEG cut short decodes in OpenCV as a frame with a grey bottom, and is refused here."""
    from PIL import Image

    for sample in samples:
        for path, what in ((sample.image, "image"), (sample.mask, "mask image")):
            if path is None:
                continue
            image_size(path, what)  # the size limit, before decoding
            try:
                with Image.open(path) as image:
                    image.load()
            except Exception as e:  # Pillow raises OSError, SyntaxError, ValueError... for bad data
                raise ClvitError(
                    f"{quote_path(path)}: not a readable {what} (corrupt or truncated: "
                    f"{str(e).splitlines()[0] if str(e) else type(e).__name__})"
                ) from None


class CavelineDataset(Dataset):
    """Samples resized to `size` = (width, height); returns dict(image 3xHxW, mask 1xHxW, weight),
    and with `unseen_rope` "ignore" also `valid` 1xHxW: 0 where the loss is not to look.
    `augment`: False, True (the strong augmentation of clvit.data.augment) or a strength name.

    `unseen_rope` "ignore": where a mask marks only the rope a person can see (`clvit synth
    --truth seen` writes the whole rope beside it, SITE/ropes/), the rest of the rope is neither
    caveline nor background: a model is not taught to call a visible-enough dark rope background
    because the renderer judged it unseen, nor to trace rope nobody can see."""

    def __init__(
        self,
        samples: list[Sample],
        size: tuple[int, int],
        augment: bool | str = False,
        unseen_rope: UnseenRope = "background",
    ):
        if unseen_rope not in get_args(UnseenRope):
            raise ValueError(f"unseen_rope {unseen_rope!r}: choose {' or '.join(get_args(UnseenRope))}")
        self.samples = list(samples)
        self.size = size
        self.ignore_unseen = unseen_rope == "ignore"
        strength = "strong" if augment is True else augment
        self.augment = training_augmentation(strength, size) if strength else None

    def __len__(self) -> int:
        return len(self.samples)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The sample's image and label at the dataset size, before augmentation: 1 caveline,
        0 background, 2 (with `unseen_rope` "ignore") rope that is not seen."""
        s = self.samples[i]
        image = read_image(s.image)
        mask = read_mask(s.mask) if s.mask is not None else np.zeros(image.shape[:2], np.uint8)
        if mask.shape != image.shape[:2]:
            raise ClvitError(
                f"{quote_path(s.mask)}: mask is {mask.shape[1]}x{mask.shape[0]} "
                f"but its image is {image.shape[1]}x{image.shape[0]}"
            )
        label = resize_mask(mask, self.size)
        rope = read_rope(s.mask, mask.shape) if self.ignore_unseen and s.mask is not None else None
        if rope is not None:  # resized on its own, so a thin unseen stretch stays ignored
            label = np.where(label > 0, np.uint8(1), resize_mask(rope & (mask == 0), self.size) * np.uint8(2))
        return resize_image(image, self.size), label

    def __getitem__(self, i: int) -> dict:
        image, label = self.load(i)
        if self.augment is not None:  # one label map, so geometry moves caveline and ignored rope alike
            out = self.augment(image=image, mask=label)
            image, label = out["image"], out["mask"]
        item = {
            "image": torch.from_numpy(normalise(image)),
            "mask": torch.from_numpy(np.ascontiguousarray(label == 1)).float().unsqueeze(0),
            "weight": torch.tensor(self.samples[i].weight, dtype=torch.float32),
        }
        if self.ignore_unseen:
            item["valid"] = torch.from_numpy(np.ascontiguousarray(label != 2)).float().unsqueeze(0)
        return item
