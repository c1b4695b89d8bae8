"""PolarBEV: camera-only bird's-eye-view vehicle segmentation with polar rasterisation,
iterative surface estimation and fused Triton kernels."""

from polarbev.config import (
    BEVGridConfig,
    ImageConfig,
    ModelConfig,
    PolarBEVConfig,
    PolarGridConfig,
    preset,
)
from polarbev.model import PolarBEV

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
