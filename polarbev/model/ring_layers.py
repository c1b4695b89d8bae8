"""Layers over a (B, C, A, R) query map whose axis A may wrap (the polar angle).

Every spatial convolution goes through :func:`polarbev.ops.ring_conv2d`, so the same module
is a ring convolution on the polar grid and a zero-padded one on the rectangular control.
"""

from __future__ import annotations

import torch
from torch import nn

from polarbev import ops


class RingConv2d(nn.Conv2d):
    """``nn.Conv2d`` with 'same' padding, circular along dim -2 when ``circular``.

    Input (B, C_in, A, R); output (B, C_out, ceil(A / stride), ceil(R / stride)). Parameters
    and their initialisation are those of ``nn.Conv2d``; the padding is done by the op. ``relu``
    (False unless :func:`fuse_epilogues` set it) and a ``residual`` passed to ``forward`` run in
    the op's epilogue: ``relu(conv(x) + residual)``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        bias: bool = True,
        circular: bool = True,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, bias=bias)
        self.circular = circular
        self.relu = False
        self.use_kernel = True  # the inference engine may keep a layer on cuDNN where that was faster

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        return ops.ring_conv2d(
            x,
            self.weight,
            self.bias,
            stride=self.stride[0],
            residual=residual,
            relu=self.relu,
            circular=self.circular,
            use_kernel=self.use_kernel,
        )

    def extra_repr(self) -> str:
        flags = (", relu=True" if self.relu else "") + ("" if self.use_kernel else ", use_kernel=False")
        return super().extra_repr() + f", circular={self.circular}" + flags


def _expect_folded(owner: nn.Module, *norms: nn.Module) -> None:
    if not all(isinstance(norm, nn.Identity) for norm in norms):
        raise ValueError(f"fusing the epilogues of {type(owner).__name__} needs its BatchNorms folded first")


class RingConvBNReLU(nn.Sequential):
    """Ring conv (no bias) -> BatchNorm -> ReLU; 3x3 stride 1 unless told otherwise."""

    def __init__(
        self, in_channels: int, out_channels: int, circular: bool, kernel_size: int = 3, stride: int = 1
    ) -> None:
        super().__init__(
            RingConv2d(in_channels, out_channels, kernel_size, stride=stride, bias=False, circular=circular),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )

    def fuse_epilogue(self) -> None:
        """With the BatchNorm folded into the conv (an ``nn.Identity``), move the ReLU into the conv's epilogue."""
        _expect_folded(self, self[1])
        self[0].relu = True
        self[2] = nn.Identity()


class RingBasicBlock(nn.Module):
    """ResNet basic block with ring convolutions; the second BN starts at zero (identity block)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, circular: bool) -> None:
        super().__init__()
        self.conv1 = RingConv2d(in_channels, out_channels, 3, stride=stride, bias=False, circular=circular)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = RingConv2d(out_channels, out_channels, 3, bias=False, circular=circular)
        self.bn2 = nn.BatchNorm2d(out_channels)
        nn.init.zeros_(self.bn2.weight)
        self.downsample: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels)
            )
        self.epilogues_fused = False

    def fuse_epilogues(self) -> None:
        """With both BatchNorms folded (``nn.Identity``), run the ReLUs and the shortcut's add in the
        convs' epilogues: ``conv2(relu(conv1(x)), residual=shortcut)`` with ReLU, two ops in all."""
        _expect_folded(self, self.bn1, self.bn2)
        self.conv1.relu = self.conv2.relu = True
        self.epilogues_fused = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.epilogues_fused:
            return self.conv2(self.conv1(x), residual=self.downsample(x))
        out = torch.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return torch.relu(out + self.downsample(x))


def fuse_epilogues(model: nn.Module) -> int:
    """Fuse the epilogues of every :class:`RingConvBNReLU` and :class:`RingBasicBlock` in ``model``
    (whose BatchNorms must all be folded: ``ValueError`` and no change otherwise), in place;
    returns how many modules changed."""
    fusable = [module for module in model.modules() if isinstance(module, RingConvBNReLU | RingBasicBlock)]
    for module in fusable:  # all checked before any changes, so a refusal leaves the model as it was
        _expect_folded(module, *((module[1],) if isinstance(module, RingConvBNReLU) else (module.bn1, module.bn2)))
    for module in fusable:
        if isinstance(module, RingConvBNReLU):
            module.fuse_epilogue()
        else:
            module.fuse_epilogues()
    return len(fusable)


def linear_resize_taps(
    in_size: int, out_size: int, wrap: bool, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Taps (i0, i1) and weight of i1 for 1-D linear resizing with half-pixel centres.

    Output index j reads source coordinate ``(j + 0.5) * in / out - 0.5``; with ``wrap`` the
    source is circular, otherwise the coordinate is clamped to [0, in - 1] (as
    ``F.interpolate(mode='bilinear', align_corners=False)`` does).
    """
    coord = (torch.arange(out_size, device=device, dtype=torch.float32) + 0.5) * (in_size / out_size) - 0.5
    if not wrap:
        coord = coord.clamp(0, in_size - 1)
    floor = torch.floor(coord)
    weight = coord - floor
    if wrap:
        i0 = torch.remainder(floor.long(), in_size)
        return i0, torch.remainder(i0 + 1, in_size), weight
    i0 = floor.long()
    return i0, (i0 + 1).clamp(max=in_size - 1), weight


def ring_resize(x: torch.Tensor, size: tuple[int, int], wrap: bool) -> torch.Tensor:
    """Bilinear resize of (B, C, A, R) to (B, C, *size), circular along A when ``wrap``."""
    for dim, out_size, circular in ((-2, size[0], wrap), (-1, size[1], False)):
        in_size = x.shape[dim]
        if in_size == out_size:
            continue
        i0, i1, weight = linear_resize_taps(in_size, out_size, circular, x.device)
        shape = [1] * x.dim()
        shape[dim] = out_size
        weight = weight.to(x.dtype).reshape(shape)
        x = x.index_select(dim, i0) * (1 - weight) + x.index_select(dim, i1) * weight
    return x


class RingUpsampleAdd(nn.Module):
    """Bilinear upsampling to the skip's size (wrap-aware), 1x1 conv, BatchNorm, add the skip.

    BatchNorm as in the authors' decoder (FIERY's has InstanceNorm); the inference engine folds it
    into the 1x1 conv like every other BatchNorm. Input (B, C_in, A, R), skip (B, C_out, A', R').
    """

    def __init__(self, in_channels: int, out_channels: int, wrap: bool) -> None:
        super().__init__()
        self.wrap = wrap
        self.project = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        upsampled = ring_resize(x, (skip.shape[-2], skip.shape[-1]), self.wrap)
        return self.project(upsampled) + skip
