"""The order of the training samples: seeded per epoch, dealt to the processes, resumable."""

from __future__ import annotations

import math

import torch
from torch.utils.data import Dataset, Sampler

from ..data.dataset import CavelineDataset


class EpochSampler(Sampler):
    """A fresh seeded permutation of the n samples per epoch, the same in every process.

    `skip` is how many samples of this epoch the run has already trained on, all processes
    together. What is left is padded to a multiple of `world` (repeating its first samples) and
    dealt round-robin: process `rank` gets every world-th sample, every process the same count.
    So after k steps of `batch` the run has used exactly the first k * batch * world samples of
    the permutation, whatever `world` is: a run resumes with any number of processes without
    repeating or leaving out a sample of the epoch. Yields `epoch * n + i` so the dataset can
    seed each sample's augmentation from it, in any worker process.
    """

    def __init__(self, n: int, seed: int, epoch: int = 0, skip: int = 0, world: int = 1, rank: int = 0):
        self.n, self.seed, self.world, self.rank = n, seed, world, rank
        self.set_epoch(epoch, skip)

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = epoch, skip

    def order(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        left = torch.randperm(self.n, generator=g).tolist()[self.skip :]
        if not left:
            return []
        padded = math.ceil(len(left) / self.world) * self.world
        left = (left * self.world)[:padded]  # equal share per process
        return left[self.rank :: self.world]

    def __iter__(self):
        return iter([self.epoch * self.n + i for i in self.order()])

    def __len__(self) -> int:
        return len(self.order())


class SeededDataset(Dataset):
    """Wraps CavelineDataset: index `epoch * n + i` -> sample i, augmentation seeded by (seed, index)."""

    def __init__(self, base: CavelineDataset, seed: int):
        self.base, self.seed = base, seed

    def __len__(self):
        return len(self.base)

    def __getitem__(self, index: int) -> dict:
        if self.base.augment is not None:
            self.base.augment.set_random_seed(self.seed * 1_000_003 + index)
        return self.base[index % len(self.base)]


def steps_per_epoch(n: int, batch: int, world: int) -> int:
    """Optimiser steps of a whole epoch of n samples: every process steps on ceil(n / world)."""
    return math.ceil(math.ceil(n / world) / batch)
