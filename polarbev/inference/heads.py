"""The three output heads as one convolution pair (an exact rewrite for inference)."""

from __future__ import annotations

import torch
from torch import nn

from polarbev.model.bev_encoder import Head, Heads
from polarbev.model.ring_layers import RingConv2d

HEAD_CHANNELS = {"segmentation": slice(0, 2), "offset": slice(2, 4), "centerness": slice(4, 5)}
"""Where each head's maps sit in the stacked (B, 5, A, R) output of :class:`MergedHeads`."""


class MergedHeads(nn.Module):
    """:class:`polarbev.model.bev_encoder.Heads` with its BatchNorms folded, as two convolutions.

    The three 3x3 ring convs read the same input, so they become one ring conv with 3C outputs
    and the ReLU in its epilogue; the three 1x1 convs become one 1x1 conv from 3C to 5 channels
    whose weight is block-diagonal (each head reads only its own C channels, so the zeros add
    nothing). Forward: (B, C, A, R) -> (B, 5, A, R) stacked as :data:`HEAD_CHANNELS`, centerness
    already through its sigmoid.
    """

    def __init__(self, heads: Heads) -> None:
        super().__init__()
        parts = [heads.segmentation, heads.offset, heads.centerness]
        convs = [self._folded_ring_conv(head) for head in parts]
        first = convs[0]
        channels = first.in_channels
        self.ring_conv = RingConv2d(channels, 3 * channels, 3, circular=first.circular)
        self.ring_conv.relu = True
        self.project = nn.Conv2d(3 * channels, 5, 1)
        with torch.no_grad():
            self.ring_conv.weight.copy_(torch.cat([conv.weight for conv in convs]))
            self.ring_conv.bias.copy_(torch.cat([conv.bias for conv in convs]))
            self.project.weight.zero_()
            for index, (head, rows) in enumerate(zip(parts, HEAD_CHANNELS.values(), strict=True)):
                columns = slice(index * channels, (index + 1) * channels)
                self.project.weight[rows, columns] = head[1].weight
                self.project.bias[rows] = head[1].bias
        self.to(device=first.weight.device, dtype=first.weight.dtype)

    @staticmethod
    def _folded_ring_conv(head: Head) -> RingConv2d:
        conv, norm = head[0][0], head[0][1]
        if not isinstance(norm, nn.Identity) or conv.bias is None:
            raise ValueError("MergedHeads needs heads whose BatchNorms are folded (polarbev.inference.fold_batchnorms)")
        return conv

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        stacked = self.project(self.ring_conv(x))
        stacked[:, HEAD_CHANNELS["centerness"]].sigmoid_()
        return stacked


def split_heads(stacked: torch.Tensor) -> dict[str, torch.Tensor]:
    """(B, 5, *) stacked head maps -> {"segmentation", "offset", "centerness"}, views of ``stacked``."""
    return {name: stacked[:, channels] for name, channels in HEAD_CHANNELS.items()}
