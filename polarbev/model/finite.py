"""The check that a model's weights are finite, before anything folds or runs them.

A checkpoint of a diverged run holds NaN or infinite weights: run, they give maps of NaN (an IoU of
0.0 in an evaluation) and, folded, BatchNorm statistics that no convolution can absorb. Both are
reported here instead, naming the tensors.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch
from torch import nn

from polarbev.errors import NonFiniteWeightsError

NAMES_SHOWN = 3
"""How many of the non-finite tensors a message names (the count covers all)."""


def non_finite_tensors(tensors: Iterable[tuple[str, object]]) -> list[str]:
    """The names of the floating-point tensors among ``(name, value)`` pairs holding a NaN or an
    infinity, in order; other values are skipped. Reads one flag per tensor back (one device sync)."""
    named = [(name, value) for name, value in tensors if isinstance(value, torch.Tensor) and value.is_floating_point()]
    named = [(name, value) for name, value in named if value.device.type != "meta" and value.numel() > 0]
    if not named:
        return []
    flags = torch.stack([torch.isfinite(value).all().to("cpu", non_blocking=True) for _, value in named]).tolist()
    return [name for (name, _), finite in zip(named, flags, strict=True) if not finite]


def check_finite_weights(weights: nn.Module | Mapping[str, object], source: str) -> None:
    """Raise :class:`polarbev.errors.NonFiniteWeightsError` when a parameter or buffer of ``weights``
    (a module, or a state dict) holds NaN or infinite values.

    The one-line message starts with ``source`` (e.g. the checkpoint's path) and names the first
    :data:`NAMES_SHOWN` such tensors and their count, e.g. ``last.pt: 12 of 310 weight tensors hold
    NaN or infinite values (image_encoder.stem.0.weight, ...); expected finite weights``.
    """
    if isinstance(weights, nn.Module):
        items = [*weights.named_parameters(), *weights.named_buffers()]
    else:
        items = list(weights.items())
    bad = non_finite_tensors(items)
    if bad:
        total = sum(isinstance(value, torch.Tensor) and value.is_floating_point() for _, value in items)
        shown = ", ".join(bad[:NAMES_SHOWN]) + (", ..." if len(bad) > NAMES_SHOWN else "")
        raise NonFiniteWeightsError(
            f"{source}: {len(bad)} of {total} weight tensors hold NaN or infinite values ({shown}); expected "
            "finite weights (a diverged training run? resume from an earlier checkpoint)"
        )
