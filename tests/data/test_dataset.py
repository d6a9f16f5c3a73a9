import cv2
import numpy as np
import pytest
import torch
from conftest import make_site

from clvit.data.dataset import CavelineDataset, find_samples
from clvit.data.frames import resize_mask
from clvit.errors import ClvitError


def test_a_two_pixel_line_survives_downscaling():
    mask = np.zeros((540, 960), np.uint8)
    cv2.line(mask, (0, 100), (959, 400), 1, 2)
    small = resize_mask(mask, (240, 135))
    assert small.shape == (135, 240)
    # every column still crosses the line
    assert (small.sum(axis=0) > 0).mean() > 0.98
    nearest = cv2.resize(mask, (240, 135), interpolation=cv2.INTER_NEAREST)
    assert (nearest.sum(axis=0) > 0).mean() < 0.9  # what the naive resize loses


def test_dataset_items(tmp_path):
    make_site(tmp_path, "a")
    ds = CavelineDataset(find_samples(tmp_path, ["a"]), size=(32, 24), augment=True)
    item = ds[0]
    assert item["image"].shape == (3, 24, 32) and item["mask"].shape == (1, 24, 32)
    assert set(torch.unique(item["mask"]).tolist()) <= {0.0, 1.0}
    assert item["weight"].item() == 1.0


def test_bad_layouts_name_the_file(tmp_path):
    with pytest.raises(ClvitError, match="does not exist"):
        find_samples(tmp_path / "nope", ["a"])
    make_site(tmp_path, "a")
    with pytest.raises(ClvitError, match="sites in .*: a"):
        find_samples(tmp_path, ["b"])
    (tmp_path / "empty" / "images").mkdir(parents=True)
    with pytest.raises(ClvitError, match="no images"):
        find_samples(tmp_path, ["empty"])
    make_site(tmp_path, "c")
    (tmp_path / "c" / "masks" / "f1.png").unlink()
    with pytest.raises(ClvitError, match=r"f1.png: no mask"):
        find_samples(tmp_path, ["c"])
    make_site(tmp_path, "d", mask_size=(60, 48))
    with pytest.raises(ClvitError, match="mask is 60x48 but its image is 64x48"):
        find_samples(tmp_path, ["d"])
    make_site(tmp_path, "e")
    (tmp_path / "e" / "images" / "f0.png").write_bytes(b"\x89PNG truncated")
    with pytest.raises(ClvitError, match="f0.png: not a readable image"):
        find_samples(tmp_path, ["e"])


def _seen_site(root, name="s"):
    """One 40x30 frame whose rope runs along row 10; only its left half is seen."""
    for sub in ("images", "masks", "ropes"):
        (root / name / sub).mkdir(parents=True)
    image = np.full((30, 40, 3), 60, np.uint8)
    rope = np.zeros((30, 40), np.uint8)
    rope[10, :] = 255
    seen = rope.copy()
    seen[:, 20:] = 0
    cv2.imwrite(str(root / name / "images" / "f.png"), image)
    cv2.imwrite(str(root / name / "masks" / "f.png"), seen)
    cv2.imwrite(str(root / name / "ropes" / "f.png"), rope)


def test_unseen_rope_is_left_out_of_the_loss_only_when_asked(tmp_path):
    _seen_site(tmp_path)
    samples = find_samples(tmp_path, ["s"])
    item = CavelineDataset(samples, size=(40, 30), unseen_rope="ignore")[0]
    mask, valid = item["mask"][0].numpy(), item["valid"][0].numpy()
    assert mask[10, :20].all() and not mask[10, 20:].any() and mask.sum() == 20  # the seen half is caveline
    assert not valid[10, 20:].any() and valid.sum() == 40 * 30 - 20  # the unseen half, and only it, is ignored
    plain = CavelineDataset(samples, size=(40, 30))[0]
    assert "valid" not in plain and plain["mask"].sum() == 20  # background: the unseen half trains as background
    # after augmentation the ignored rope still lies beside the caveline, never on it
    augmented = CavelineDataset(samples, size=(40, 30), augment="basic", unseen_rope="ignore")
    for _ in range(8):  # each call draws its own flips and affine
        item = augmented[0]
        assert ((item["mask"] > 0) & (item["valid"] == 0)).sum() == 0
        assert item["mask"].sum() > 0 and (item["valid"] == 0).sum() > 0
    with pytest.raises(ValueError, match="unseen_rope"):
        CavelineDataset(samples, size=(40, 30), unseen_rope="maybe")


def test_ignore_on_a_site_without_ropes_changes_nothing(tmp_path):
    make_site(tmp_path, "a")
    samples = find_samples(tmp_path, ["a"])
    item = CavelineDataset(samples, size=(32, 24), unseen_rope="ignore")[0]
    assert item["valid"].min() == 1
    assert torch.equal(item["mask"], CavelineDataset(samples, size=(32, 24))[0]["mask"])
