"""Learned BEV queries: polar embedding decomposition (PED) or one embedding per cell."""

from __future__ import annotations

import torch
from torch import nn


class GridQueries(nn.Module):
    """Queries of a (A, R) grid, each of 2C channels split into a positional and a content half.

    With ``decomposed=True`` (PED) the query of cell (a, r) is ``q_axis0[a] + q_axis1[r]``
    (A + R embeddings, the angle and the radius on the polar grid); otherwise every cell owns
    one embedding (A * R of them).
    """

    def __init__(self, shape: tuple[int, int], channels: int, decomposed: bool = True) -> None:
        super().__init__()
        self.shape = shape
        self.channels = channels
        self.decomposed = decomposed
        if decomposed:
            self.axis0 = nn.Parameter(torch.empty(shape[0], 2 * channels))
            self.axis1 = nn.Parameter(torch.empty(shape[1], 2 * channels))
            nn.init.trunc_normal_(self.axis0, std=0.02)
            nn.init.trunc_normal_(self.axis1, std=0.02)
        else:
            self.cells = nn.Parameter(torch.empty(shape[0], shape[1], 2 * channels))
            nn.init.trunc_normal_(self.cells, std=0.02)

    def forward(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Positional and content queries, each (A * R, C) in row-major cell order."""
        queries = self.axis0[:, None, :] + self.axis1[None, :, :] if self.decomposed else self.cells
        queries = queries.reshape(self.shape[0] * self.shape[1], 2 * self.channels)
        return queries[:, : self.channels], queries[:, self.channels :]
