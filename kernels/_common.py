"""Helpers shared by the kernel launchers: output allocation and autotuning candidates."""

from __future__ import annotations

import torch
import triton

from . import interpreting


def new_output(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device, poison: bool) -> torch.Tensor:
    """A buffer every element of which a kernel must write; NaN-filled with ``poison`` (so an unwritten one shows)."""
    if poison:
        return torch.full(shape, float("nan"), dtype=dtype, device=device)
    return torch.empty(shape, dtype=dtype, device=device)


def tuning_configs(configs: list[triton.Config]) -> list[triton.Config]:
    """The autotuning candidates, or only the first of them in the interpreter (where timing means nothing)."""
    return configs[:1] if interpreting() else configs
