"""The deterministic-mode switch of the fused ops' backward passes.

Deterministic mode replaces the float32 atomic scatter of the feature gradient (``polar_sample``)
and of the polar-map gradient (``polar_to_cartesian``) by a sort and a fixed-order gather, so that
repeated backward passes are bit-identical. It is on when ``set_deterministic(True)`` was called,
or, while no explicit choice was made, when ``POLARBEV_DETERMINISTIC=1`` or
``torch.use_deterministic_algorithms(True)`` is in effect. Under ``torch.compile`` it is read when
the backward graph is traced.
"""

from __future__ import annotations

import os

import torch

_choice: bool | None = None


def set_deterministic(enabled: bool | None) -> None:
    """Force deterministic mode on (True) or off (False); None returns to the environment's choice."""
    global _choice
    _choice = enabled


def deterministic() -> bool:
    """Whether the backward passes of the fused kernels must be deterministic now."""
    if _choice is not None:
        return _choice
    return os.environ.get("POLARBEV_DETERMINISTIC", "0") == "1" or torch.are_deterministic_algorithms_enabled()
