"""BEV encoder-decoder (ResNet-18 layers 1-3, three upsample-and-add stages) and the heads,
all on the (B, C, A, R) query map with ring convolutions."""

from __future__ import annotations

import torch
from torch import nn

from polarbev.model.ring_layers import RingBasicBlock, RingConvBNReLU, RingUpsampleAdd


def resnet_layer(in_channels: int, out_channels: int, stride: int, circular: bool) -> nn.Sequential:
    """Two basic blocks, the first with ``stride``."""
    return nn.Sequential(
        RingBasicBlock(in_channels, out_channels, stride, circular),
        RingBasicBlock(out_channels, out_channels, 1, circular),
    )


class BEVEncoderDecoder(nn.Module):
    """(B, C, A, R) -> (B, C, A, R): 7x7/2 stem, layers of 64/128/256 channels at strides
    2/4/8, then back up to full resolution adding the skips (input, layer1, layer2)."""

    def __init__(self, channels: int, circular: bool) -> None:
        super().__init__()
        self.stem = RingConvBNReLU(channels, 64, circular, kernel_size=7, stride=2)
        self.layer1 = resnet_layer(64, 64, 1, circular)
        self.layer2 = resnet_layer(64, 128, 2, circular)
        self.layer3 = resnet_layer(128, 256, 2, circular)
        self.up3 = RingUpsampleAdd(256, 128, circular)
        self.up2 = RingUpsampleAdd(128, 64, circular)
        self.up1 = RingUpsampleAdd(64, channels, circular)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip1 = x
        skip2 = self.layer1(self.stem(x))
        skip3 = self.layer2(skip2)
        out = self.layer3(skip3)
        out = self.up3(out, skip3)
        out = self.up2(out, skip2)
        return self.up1(out, skip1)


class Head(nn.Sequential):
    """Ring 3x3 conv -> BN -> ReLU -> 1x1 conv to ``out_channels``."""

    def __init__(self, channels: int, out_channels: int, circular: bool) -> None:
        super().__init__(RingConvBNReLU(channels, channels, circular), nn.Conv2d(channels, out_channels, 1))


class Heads(nn.Module):
    """Segmentation (2 logits), instance offset (2) and centerness (1, sigmoid) on (B, C, A, R)."""

    def __init__(self, channels: int, circular: bool) -> None:
        super().__init__()
        self.segmentation = Head(channels, 2, circular)
        self.offset = Head(channels, 2, circular)
        self.centerness = Head(channels, 1, circular)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {
            "segmentation": self.segmentation(x),
            "offset": self.offset(x),
            "centerness": torch.sigmoid(self.centerness(x)),
        }
