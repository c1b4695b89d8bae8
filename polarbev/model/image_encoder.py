"""Image encoder: EfficientNet-B4 cut at stride 16, fused to a stride-8, C-channel map."""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn.functional as F
from efficientnet_pytorch import EfficientNet
from torch import nn

from polarbev.model.pretrained import IMAGENET, RANDOM_INIT_WARNING, imagenet_weights

LOGGER = logging.getLogger(__name__)


def block_stride(block: nn.Module) -> int:
    """The spatial stride of one EfficientNet MBConv block."""
    stride = block._block_args.stride
    return int(stride[0] if isinstance(stride, (list, tuple)) else stride)


def stride16_cut(blocks: list[nn.Module]) -> tuple[int, int]:
    """(index of the last stride-8 block, index of the last stride-16 block) of an EfficientNet.

    The stem has stride 2; for EfficientNet-B4 these are blocks 9 (56 channels) and 21 (160).
    """
    reduction = 2
    last = {}
    for index, block in enumerate(blocks):
        reduction *= block_stride(block)
        last[reduction] = index
    if 8 not in last or 16 not in last:
        raise ValueError("the EfficientNet variant has no stride-8 and stride-16 stages")
    return last[8], last[16]


_DROPPED_PREFIXES = ("_conv_head.", "_bn1.", "_fc.", "_avg_pooling.", "_dropout.")

BN_MOMENTUM = 0.1
"""Momentum of every BatchNorm of the encoder, as the authors train it (efficientnet-pytorch's own is 0.01)."""


def set_bn_momentum(module: nn.Module, momentum: float) -> None:
    """Set the running-statistics momentum of every BatchNorm in ``module``."""
    for layer in module.modules():
        if isinstance(layer, nn.BatchNorm2d):
            layer.momentum = momentum


class ConvBNReLU(nn.Sequential):
    """3x3 conv (no bias) -> BatchNorm -> ReLU, 'same' padding."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(
            nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class ImageEncoder(nn.Module):
    """EfficientNet blocks up to the end of the stride-16 stage (0..21 for B4); the stride-16 map
    is upsampled x2, concatenated with the stride-8 map, fused by two 3x3 conv-BN-ReLU layers and
    projected to ``out_channels``.

    Input (B, 3, H, W) normalised images; output (B, out_channels, H/8, W/8).

    Every BatchNorm has momentum :data:`BN_MOMENTUM`; in training mode block ``i`` of the ``len(blocks)``
    kept ones drops its residual branch at rate ``drop_connect_rate * i / len(blocks)`` (0.2 * i / 22 for
    B4, the authors' schedule).

    ``pretrained``: ``"imagenet"`` (efficientnet-pytorch's published weights of ``name``, downloaded once
    into the torch hub cache, :func:`polarbev.model.pretrained.imagenet_weights`) or a local EfficientNet
    state dict to start from; without one a warning says the backbone starts from random init.
    ``weights_from_checkpoint=True``: the caller loads every weight next, so neither is done.
    """

    def __init__(
        self,
        out_channels: int = 64,
        pretrained: str | None = None,
        name: str = "efficientnet-b4",
        *,
        weights_from_checkpoint: bool = False,
    ) -> None:
        super().__init__()
        self.name = name
        backbone = EfficientNet.from_name(name)
        backbone.set_swish(memory_efficient=False)  # plain x*sigmoid(x): traceable and exportable
        self.drop_connect_rate = backbone._global_params.drop_connect_rate or 0.0
        self.stem = nn.Sequential(backbone._conv_stem, backbone._bn0, backbone._swish)
        last_stride8, self.last_block = stride16_cut(list(backbone._blocks))
        self.blocks = nn.ModuleList(list(backbone._blocks)[: self.last_block + 1])
        stride8_channels = self.blocks[last_stride8]._block_args.output_filters
        stride16_channels = self.blocks[-1]._block_args.output_filters
        self.fuse = nn.Sequential(
            ConvBNReLU(stride8_channels + stride16_channels, 128),
            ConvBNReLU(128, 128),
            nn.Conv2d(128, out_channels, 1),
        )
        set_bn_momentum(self, BN_MOMENTUM)
        if weights_from_checkpoint:
            LOGGER.debug("encoder built for weights loaded next (a checkpoint): no pretrained or random-init start")
        elif pretrained is not None:
            self.load_backbone(imagenet_weights(name) if pretrained == IMAGENET else pretrained)
        else:
            LOGGER.warning(RANDOM_INIT_WARNING)

    def load_backbone(self, path: str | Path) -> None:
        """Load ImageNet weights of the full EfficientNet (its own key names) from a local file.

        Keys of the removed head and of the blocks past the stride-16 stage are ignored; a missing key
        of a kept layer raises ``ValueError``.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"pretrained encoder weights not found: {path} (expected an EfficientNet state dict)"
            )
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:
            raise ValueError(f"cannot read pretrained encoder weights {path}: {error}") from error
        if not isinstance(state, dict):
            raise ValueError(f"{path} holds a {type(state).__name__}, expected an EfficientNet state dict")
        renamed = {}
        for key, value in state.items():
            if key.startswith(_DROPPED_PREFIXES):
                continue
            if key.startswith("_blocks."):
                index = int(key.split(".")[1])
                if index > self.last_block:
                    continue
                renamed["blocks." + key[len("_blocks.") :]] = value
            elif key.startswith("_conv_stem."):
                renamed["stem.0." + key[len("_conv_stem.") :]] = value
            elif key.startswith("_bn0."):
                renamed["stem.1." + key[len("_bn0.") :]] = value
        own = {key for key in self.state_dict() if not key.startswith("fuse.")}
        missing = sorted(own - set(renamed))
        if missing:
            raise ValueError(f"{path} lacks {len(missing)} backbone weights, e.g. {missing[:3]}")
        try:
            self.load_state_dict(renamed, strict=False)
        except RuntimeError as error:
            raise ValueError(f"{path} does not fit this encoder ({self.name}): {error}") from error
        LOGGER.info("loaded pretrained encoder weights from %s", path)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.stem(images)
        stride8 = x
        for index, block in enumerate(self.blocks):
            previous = x
            rate = self.drop_connect_rate * index / len(self.blocks) if self.training else None
            x = block(x, drop_connect_rate=rate)
            if x.shape[-1] < previous.shape[-1]:
                stride8 = previous  # the last map before a resolution drop
        # After the loop, `stride8` holds the map before the last drop (stride 8) and x is stride 16.
        upsampled = F.interpolate(x, size=stride8.shape[-2:], mode="bilinear", align_corners=False)
        return self.fuse(torch.cat([stride8, upsampled], dim=1))
