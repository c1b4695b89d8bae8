"""Array conversion shared by the plotting modules."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def to_numpy(array: Any) -> np.ndarray:
    """A numpy array from a numpy array (no copy) or a torch tensor (detached, on the CPU;
    half and bfloat16 become float32, which numpy and matplotlib take)."""
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu()
        if array.dtype in (torch.float16, torch.bfloat16):
            array = array.float()
        return array.numpy()
    return np.asarray(array)
