"""The hypothetical surface and one iteration of height-based multi-view sampling."""

from __future__ import annotations

import math

import torch
from torch import nn

from polarbev import ops
from polarbev.model.ring_layers import RingConvBNReLU


class SurfaceInit(nn.Module):
    """Initial height logit: ``logit((z_hypo - Z_inf) / (Z_sup - Z_inf)) + Linear(positional)``.

    The linear map starts at zero, so the surface starts flat at ``z_hypo``.
    """

    def __init__(self, channels: int, z_range: tuple[float, float], z_hypothesis: float) -> None:
        super().__init__()
        fraction = (z_hypothesis - z_range[0]) / (z_range[1] - z_range[0])
        self.prior_logit = math.log(fraction / (1 - fraction))
        self.offset = nn.Linear(channels, 1)
        nn.init.zeros_(self.offset.weight)
        nn.init.zeros_(self.offset.bias)

    def forward(self, positional: torch.Tensor) -> torch.Tensor:
        """(P, C) positional queries -> (P,) height logits."""
        return self.prior_logit + self.offset(positional).squeeze(-1)


def logit_to_height(logit: torch.Tensor, z_range: tuple[float, float]) -> torch.Tensor:
    """Height logit h -> z = sigmoid(h) * (Z_sup - Z_inf) + Z_inf metres."""
    return torch.sigmoid(logit) * (z_range[1] - z_range[0]) + z_range[0]


class SamplingIteration(nn.Module):
    """One iteration t: sample at the current heights, update the content, refine the surface.

    The last iteration has no surface update (``update_height=False``): nothing would read it.

    Shapes: image features (B, N, Hf, Wf, C) channels-last, lidar2img (B, N, 4, 4), cells
    (P, 2) metres, positional (P, C), content (B, C, A, R), height logits (B, P).
    """

    def __init__(
        self,
        channels: int,
        num_cameras: int,
        grid_shape: tuple[int, int],
        circular: bool,
        learned_camera_weights: bool,
        update_height: bool = True,
    ) -> None:
        super().__init__()
        self.grid_shape = grid_shape
        self.camera_weights = nn.Linear(channels, num_cameras) if learned_camera_weights else None
        self.fuse = nn.Linear(channels, channels)
        self.blocks = nn.Sequential(
            RingConvBNReLU(channels, channels, circular), RingConvBNReLU(channels, channels, circular)
        )
        self.height_update: nn.Sequential | None = None
        if update_height:
            self.height_update = nn.Sequential(
                nn.Linear(channels, channels), nn.ReLU(inplace=True), nn.Linear(channels, 1)
            )
            nn.init.zeros_(self.height_update[-1].weight)
            nn.init.zeros_(self.height_update[-1].bias)

    def forward(
        self,
        features: torch.Tensor,
        lidar2img: torch.Tensor,
        cells: torch.Tensor,
        positional: torch.Tensor,
        content: torch.Tensor,
        height_logit: torch.Tensor,
        z_range: tuple[float, float],
        image_size: tuple[int, int],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns the new content (B, C, A, R), the new height logits (B, P) and the heights
        (B, P) metres at which this iteration sampled."""
        batch, channels = content.shape[:2]
        heights = logit_to_height(height_logit, z_range)
        content_cells = content.flatten(2).transpose(1, 2)  # (B, P, C)
        weights = None
        if self.camera_weights is not None:
            weights = torch.sigmoid(self.camera_weights(content_cells + positional))
        sampled = ops.polar_sample(features, lidar2img, cells, heights, weights, image_size=image_size)
        content_cells = content_cells + self.fuse(sampled.to(content_cells.dtype))
        content = content_cells.transpose(1, 2).reshape(batch, channels, *self.grid_shape)
        content = self.blocks(content)
        if self.height_update is not None:
            update = self.height_update(content.flatten(2).transpose(1, 2)).squeeze(-1)
            height_logit = height_logit + update.to(height_logit.dtype)
        return content, height_logit, heights
