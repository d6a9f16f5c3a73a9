"""Augmentation keeps thin masks on their lines: every geometric transform moves the mask with the
image, photometric ones leave it alone, and the whole pipeline keeps sizes and {0, 1} masks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from clvit.data.augment import (
    geometric_transforms,
    photometric_transforms,
    training_augmentation,
)

SIZE = (160, 96)


def _line_frame(width_px: int, seed: int):
    """A dark noisy frame with one bright line and its mask (the same pixels)."""
    rng = np.random.default_rng(seed)
    image = rng.integers(10, 50, (SIZE[1], SIZE[0], 3)).astype(np.uint8)
    mask = np.zeros(image.shape[:2], np.uint8)
    x0, x1 = rng.integers(0, SIZE[0], 2)
    cv2.line(mask, (int(x0), 0), (int(x1), SIZE[1] - 1), 1, width_px, cv2.LINE_8)
    image[mask > 0] = 250
    return image, mask


def _only(transform):
    import albumentations as A

    transform.p = 1.0
    return A.Compose([transform])


@pytest.mark.parametrize("index", range(len(geometric_transforms(SIZE))))
@pytest.mark.parametrize("width_px", [1, 3])
def test_geometric_transform_moves_the_mask_with_the_line(index, width_px):
    transform = geometric_transforms(SIZE)[index]
    aug = _only(transform)
    for seed in range(4):
        image, mask = _line_frame(width_px, seed)
        aug.set_random_seed(seed)
        out = aug(image=image, mask=mask)
        new_image, new_mask = out["image"], out["mask"]
        assert new_image.shape == image.shape and new_mask.shape == mask.shape
        assert set(np.unique(new_mask)) <= {0, 1}
        if not new_mask.any():
            continue
        grey = new_image.max(axis=2)
        # mask pixels sit on the bright line ...
        assert np.median(grey[new_mask > 0]) > 150, type(transform).__name__
        # ... and the bright line (where not covered by a dropout patch) is in the mask, give or take a pixel
        near_mask = cv2.dilate(new_mask, np.ones((3, 3), np.uint8)) > 0
        bright = grey > 200
        if type(transform).__name__ != "CoarseDropout":
            assert near_mask[bright].mean() > 0.9, type(transform).__name__


def test_dropout_clears_the_mask_it_covers():
    import albumentations as A

    aug = _only(
        A.CoarseDropout(
            num_holes_range=(3, 3), hole_height_range=(0.3, 0.4), hole_width_range=(0.3, 0.4), fill=0, fill_mask=0
        )
    )
    covered_line = 0
    for seed in range(6):
        image, mask = _line_frame(3, seed)
        aug.set_random_seed(seed)
        out = aug(image=image, mask=mask)
        hole = out["image"].max(axis=2) == 0  # the frame is never black outside a hole
        assert not out["mask"][hole].any() and np.array_equal(out["mask"][~hole], mask[~hole])
        covered_line += int(mask[hole].sum())
    assert covered_line > 0


@pytest.mark.parametrize("index", range(len(photometric_transforms())))
def test_photometric_transform_leaves_the_mask(index):
    aug = _only(photometric_transforms()[index])
    image, mask = _line_frame(1, index)
    aug.set_random_seed(index)
    out = aug(image=image, mask=mask)
    assert np.array_equal(out["mask"], mask) and out["image"].shape == image.shape


def test_whole_pipeline_keeps_size_and_changes_frames():
    aug = training_augmentation("strong", SIZE)
    image, mask = _line_frame(1, 0)
    changed = 0
    for seed in range(10):
        aug.set_random_seed(seed)
        out = aug(image=image, mask=mask)
        assert out["image"].shape == image.shape and set(np.unique(out["mask"])) <= {0, 1}
        changed += not np.array_equal(out["image"], image)
    assert changed >= 9
    with pytest.raises(ValueError, match="choose one of"):
        training_augmentation("wild", SIZE)


@pytest.mark.parametrize("strength", ["strong", "basic"])
def test_seeded_transforms_fire_independently(strength):
    """Training seeds the pipeline per sample; each transform must still decide on its own (with
    albumentations' own seeding they all fire together or not at all)."""
    aug = training_augmentation(strength, SIZE)
    aug.save_applied_params = True
    image, mask = _line_frame(1, 0)
    applied = []
    for seed in range(120):
        aug.set_random_seed(seed)
        applied.append({name for name, _ in aug(image=image, mask=mask)["applied_transforms"]})
    flips = np.array(["HorizontalFlip" in a for a in applied])
    vflips = np.array(["VerticalFlip" in a for a in applied])
    assert 0.35 < flips.mean() < 0.65 and 0.08 < vflips.mean() < 0.35  # p = 0.5 and 0.2
    # independent: P(both) ~ 0.5 * 0.2 = 0.1; fired together they would be 0.2
    assert (flips & vflips).mean() < 0.16
    assert sum(not a for a in applied) < 10
    aug.set_random_seed(7)
    first = aug(image=image, mask=mask)["image"]
    aug.set_random_seed(7)
    assert np.array_equal(aug(image=image, mask=mask)["image"], first)  # still reproducible
