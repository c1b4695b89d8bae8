"""Batching: a collate function for :class:`~polarbev.data.NuScenesBEV` samples and a DataLoader factory."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack tensors along a new batch dimension (recursing into nested dicts such as ``targets``) and
    gather everything else (strings) into lists. ``ValueError`` names a key whose shapes differ."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    batch: dict[str, Any] = {}
    for key, first in samples[0].items():
        values = [sample[key] for sample in samples]
        if isinstance(first, Mapping):
            batch[key] = collate(values)
        elif isinstance(first, torch.Tensor):
            shapes = {tuple(value.shape) for value in values}
            if len(shapes) > 1:
                raise ValueError(f"collate: {key!r} has different shapes across the batch: {sorted(shapes)}")
            batch[key] = torch.stack(values)
        else:
            batch[key] = list(values)
    return batch


def make_dataloader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool,
    num_workers: int,
    distributed: bool = False,
    seed: int = 0,
    drop_last: bool = False,
    pin_memory: bool = False,
) -> DataLoader:
    """A DataLoader with :func:`collate`.

        With ``distributed`` (and ``torch.distributed`` initialised) each rank reads its own shard through a
        ``DistributedSampler`` (call ``loader.sampler.set_epoch(epoch)`` every epoch to reshuffle); without it,
        shuffling uses a generator seeded with ``seed``. Workers stay alive between epochs. ``pin_memory``
    puts batches in page-locked memory, so that their copy to a GPU can be asynchronous.
    """
    sampler = None
    generator = None
    if distributed and dist.is_available() and dist.is_initialized():
        sampler = DistributedSampler(dataset, shuffle=shuffle, seed=seed, drop_last=drop_last)
        shuffle = False
    elif shuffle:
        generator = torch.Generator().manual_seed(seed)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=collate,
        drop_last=drop_last,
        generator=generator,
        pin_memory=pin_memory,
        persistent_workers=num_workers > 0,
    )
