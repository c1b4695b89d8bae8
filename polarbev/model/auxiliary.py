"""Deep supervision: per-cell heads on the query features after every iteration but the last."""

from __future__ import annotations

import torch
from torch import nn


class CellMLP(nn.Sequential):
    """Linear -> LayerNorm -> ReLU -> Linear over the channels of every cell of a (B, C, A, R) map.

    Input (B, C, A, R); output (B, out_channels, A, R). The same weights act on every cell.
    """

    def __init__(self, channels: int, out_channels: int) -> None:
        super().__init__(
            nn.Linear(channels, channels),
            nn.LayerNorm(channels),
            nn.ReLU(inplace=True),
            nn.Linear(channels, out_channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class AuxiliaryHeads(nn.Module):
    """The three predictions of one iteration's query features (B, C, A, R), on the query grid:
    ``segmentation`` (B, 2, A, R) logits, ``offset`` (B, 2, A, R) Cartesian cells and ``centerness``
    (B, 1, A, R) in [0, 1] (a sigmoid), like :class:`polarbev.model.bev_encoder.Heads` but per cell."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.segmentation = CellMLP(channels, 2)
        self.offset = CellMLP(channels, 2)
        self.centerness = CellMLP(channels, 1)

    def forward(self, content: torch.Tensor) -> dict[str, torch.Tensor]:
        return {
            "segmentation": self.segmentation(content),
            "offset": self.offset(content),
            "centerness": torch.sigmoid(self.centerness(content)),
        }
