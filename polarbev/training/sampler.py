"""A resumable, rank-sharded training sampler."""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import Sampler


class ResumableShardedSampler(Sampler[int]):
    """Shuffled indices of a dataset of ``size``, one permutation per epoch from ``seed + epoch``,
    split over ``world_size`` ranks as ``DistributedSampler`` does (padded by wrapping around so
    every rank sees the same count), starting ``start`` samples into this rank's share.

    Call :meth:`set_position` before iterating; the same (seed, epoch) gives the same order
    anywhere, which is what makes ``--resume`` continue exactly.
    """

    def __init__(self, size: int, rank: int = 0, world_size: int = 1, seed: int = 0) -> None:
        if size < 1:
            raise ValueError("the training split is empty")
        self.size, self.rank, self.world_size, self.seed = size, rank, world_size, seed
        self.per_rank = -(-size // world_size)
        self.epoch, self.start = 0, 0

    def set_position(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def __iter__(self) -> Iterator[int]:
        generator = torch.Generator().manual_seed(self.seed + self.epoch)
        order = torch.randperm(self.size, generator=generator).tolist()
        order = (order * self.world_size)[: self.per_rank * self.world_size]
        return iter(order[self.rank :: self.world_size][self.start :])

    def __len__(self) -> int:
        return self.per_rank - self.start
