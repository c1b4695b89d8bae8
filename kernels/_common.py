"""Helpers shared by the kernel launchers: interpreter detection, output allocation, configs."""

from __future__ import annotations

import os

import torch
import triton

KERNEL_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
"""Input dtypes the kernels take; they always accumulate in float32."""


def interpreting() -> bool:
    """True when Triton runs kernels on the CPU (``TRITON_INTERPRET=1``)."""
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def poisoning() -> bool:
    """True when ``POLARBEV_POISON_OUTPUTS=1``: outputs start as NaN so an unwritten element shows."""
    return os.environ.get("POLARBEV_POISON_OUTPUTS", "0") == "1"


def new_output(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """An output buffer every element of which the kernel must write (NaN-filled when poisoning)."""
    if poisoning():
        return torch.full(shape, float("nan"), dtype=dtype, device=device)
    return torch.empty(shape, dtype=dtype, device=device)


def tuning_configs(configs: list[triton.Config]) -> list[triton.Config]:
    """The autotuning candidates, or only the first of them in the interpreter (where timing means nothing)."""
    return configs[:1] if interpreting() else configs


def check_inputs(*tensors: torch.Tensor) -> None:
    """Raise if a tensor is on a device the kernels cannot run on here."""
    for tensor in tensors:
        if not (tensor.is_cuda or (interpreting() and tensor.device.type == "cpu")):
            raise RuntimeError(
                f"the Triton kernels need CUDA tensors (or CPU tensors with TRITON_INTERPRET=1), got {tensor.device}"
            )
