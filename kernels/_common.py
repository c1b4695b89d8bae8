"""Helpers shared by the kernel launchers: interpreter detection, output allocation, configs."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import torch
import triton
from triton.runtime.autotuner import Autotuner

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


class TunedLauncher:
    """Launches an autotuned kernel, skipping the autotuner once it has chosen a config for a key.

    ``triton.autotune`` rebuilds argument dicts and its cache key on every call: tens of µs of
    Python per launch, which is most of an eager step at small batch. After the first call with a
    given ``key`` (which runs the autotuner), calls with that key launch the JIT function directly
    with the config the autotuner chose. ``key`` must determine the autotuner's own key (its key
    arguments and the dtypes of the tensor arguments); any config gives the same result, so a
    coarser key would only cost speed.
    """

    def __init__(self, kernel: Autotuner) -> None:
        self.kernel = kernel
        self._chosen: dict[tuple, dict[str, Any]] = {}

    def __call__(self, grid: Callable[[dict], tuple[int, ...]], key: tuple, *args: Any, **kwargs: Any) -> None:
        chosen = self._chosen.get(key)
        if chosen is None:
            self.kernel[grid](*args, **kwargs)
            self._chosen[key] = self.kernel.best_config.all_kwargs()
        else:
            self.kernel.fn[grid](*args, **kwargs, **chosen)
