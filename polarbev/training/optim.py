"""Optimiser and learning-rate schedule of the recipe: AdamW and a one-cycle LR."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


def build_optimizer(parameters: Iterable[nn.Parameter], weight_decay: float, fused: bool) -> torch.optim.AdamW:
    """AdamW over ``parameters`` (the schedule sets the learning rate); ``fused`` (CUDA only) updates
    all of them in one kernel instead of a loop of elementwise ops per tensor."""
    return torch.optim.AdamW(list(parameters), lr=1.0, weight_decay=weight_decay, fused=fused)


def build_scheduler(
    optimizer: torch.optim.Optimizer, max_lr: float, total_steps: int
) -> torch.optim.lr_scheduler.OneCycleLR:
    """One-cycle LR stepped every optimiser step: from max_lr / 10 up to max_lr over the first
    30 % of ``total_steps``, then down to max_lr / 100; no momentum cycling."""
    return torch.optim.lr_scheduler.OneCycleLR(
        optimizer,
        max_lr=max_lr,
        total_steps=total_steps,
        pct_start=0.3,
        div_factor=10.0,
        final_div_factor=10.0,
        cycle_momentum=False,
    )
