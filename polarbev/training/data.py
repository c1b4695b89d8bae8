"""Datasets and loaders of a training run."""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader, Dataset, Subset

from polarbev.config import PolarBEVConfig
from polarbev.training.config import TrainConfig
from polarbev.training.distributed import DistributedContext
from polarbev.training.evaluation import LabelSets, evaluation_label_sets
from polarbev.training.interrupt import ignore_interrupts


def build_datasets(
    cfg: TrainConfig, model_config: PolarBEVConfig, verbose: bool = False
) -> tuple[Dataset, Dataset, LabelSets]:
    """The training split (targets ``"train"`` on the model's grid and ``cfg.visibility``), the
    validation split (every evaluation label set), and those label sets. One devkit instance is
    shared by both; ``verbose`` lets it report its table loading (half a minute for v1.0-trainval)."""
    from polarbev.data import NuScenesBEV
    from polarbev.data.tables import load_devkit

    nusc = load_devkit(cfg.dataroot, cfg.version, verbose=verbose)
    train_set = NuScenesBEV(
        cfg.dataroot,
        cfg.version,
        cfg.train_split,
        image=model_config.image,
        label_sets={"train": (model_config.bev, cfg.visibility)},
        nusc=nusc,
    )
    label_sets = evaluation_label_sets(model_config)
    val_set = NuScenesBEV(
        cfg.dataroot, cfg.version, cfg.val_split, image=model_config.image, label_sets=label_sets, nusc=nusc
    )
    if cfg.max_val_samples is not None:
        val_set = Subset(val_set, range(min(cfg.max_val_samples, len(val_set))))
    return train_set, val_set, label_sets


def evaluation_batches(dataset: Dataset, context: DistributedContext, batch_size: int, num_workers: int) -> DataLoader:
    """This rank's share of ``dataset`` (samples rank, rank + world, ...; no padding, so pooled
    counters over the ranks equal a single-process pass), in order.

    The loader has its own random generator, so a validation pass leaves the global RNG (and with
    it the training that follows) as it was; its workers ignore Ctrl-C, which the main process handles.
    """
    from polarbev.data import collate

    share = Subset(dataset, range(context.rank, len(dataset), context.world_size))
    return DataLoader(
        share,
        batch_size=batch_size,
        num_workers=num_workers,
        collate_fn=collate,
        worker_init_fn=ignore_interrupts,
        generator=torch.Generator(),
    )
