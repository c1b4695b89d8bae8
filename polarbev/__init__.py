"""PolarBEV: camera-only bird's-eye-view vehicle segmentation with polar rasterisation,
iterative surface estimation and fused Triton kernels.

``PolarBEV`` is imported on first use, so the configuration, ops, losses and metrics import
without the image-encoder dependency.
"""

from typing import Any

from polarbev.config import (
    BEVGridConfig,
    ImageConfig,
    ModelConfig,
    PolarBEVConfig,
    PolarGridConfig,
    preset,
)

__all__ = [
    "BEVGridConfig",
    "ImageConfig",
    "ModelConfig",
    "PolarBEV",
    "PolarBEVConfig",
    "PolarGridConfig",
    "preset",
]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name == "PolarBEV":
        from polarbev.model import PolarBEV

        return PolarBEV
    raise AttributeError(f"module 'polarbev' has no attribute {name!r}")
