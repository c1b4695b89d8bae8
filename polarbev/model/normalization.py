"""ImageNet normalisation of uint8 camera images on their device (the model's first step)."""

from __future__ import annotations

import torch

from polarbev.config import ImageConfig


def pixel_statistics(image: ImageConfig, device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``image.mean`` and ``image.std`` (RGB, in [0, 1] units) as float32 (3, 1, 1) tensors on ``device``."""
    mean = torch.tensor(image.mean, dtype=torch.float32, device=device).view(3, 1, 1)
    std = torch.tensor(image.std, dtype=torch.float32, device=device).view(3, 1, 1)
    return mean, std


def normalize_images(images: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """uint8 RGB images (..., 3, H, W), 0..255 -> ``(images / 255 - mean) / std`` in ``dtype``.

    ``mean`` and ``std`` are float32 (3, 1, 1) (:func:`pixel_statistics`) on the images' device. The
    arithmetic is float32 whatever ``dtype`` (also under ``torch.autocast``, which leaves it alone), so
    the result equals float32 normalisation on the CPU followed by a cast to ``dtype``.
    """
    return ((images.float() / 255.0 - mean) / std).to(dtype)
