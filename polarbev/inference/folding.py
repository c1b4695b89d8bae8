"""Folding each BatchNorm that directly follows a convolution into that convolution (inference only)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn


@torch.no_grad()
def fold_into_conv(conv: nn.Conv2d, norm: nn.BatchNorm2d) -> None:
    """Make ``conv`` compute ``norm(conv(x))`` with ``norm``'s running statistics, in place.

    ``W' = W * s`` and ``b' = (b - mean) * s + beta`` per output channel, with
    ``s = gamma / sqrt(var + eps)``; worked out in float64, stored in ``conv``'s dtype. Grouped and
    depthwise convolutions fold the same way (``s`` scales output channels).
    """
    if norm.running_mean is None or norm.running_var is None:
        raise ValueError(f"cannot fold {norm}: it tracks no running statistics")
    if norm.num_features != conv.out_channels:
        raise ValueError(f"cannot fold {norm} into {conv}: {norm.num_features} != {conv.out_channels} channels")
    scale = norm.running_var.double().add(norm.eps).rsqrt()
    shift = -norm.running_mean.double() * scale
    if norm.affine:
        scale = scale * norm.weight.double()
        shift = shift * norm.weight.double() + norm.bias.double()
    bias = shift if conv.bias is None else conv.bias.double() * scale + shift
    conv.weight.copy_(conv.weight.double() * scale.reshape(-1, 1, 1, 1))
    conv.bias = nn.Parameter(bias.to(conv.weight.dtype), requires_grad=conv.weight.requires_grad)


def conv_batchnorm_pairs(model: nn.Module, run: Callable[[], object]) -> list[tuple[str, str]]:
    """(conv name, BatchNorm name) of every ``nn.BatchNorm2d`` whose input is the output of an
    ``nn.Conv2d`` (subclasses included), found by hooks while ``run()`` calls ``model`` once.

    A module called more than once with different partners is left out, and so is a BatchNorm in
    training mode (its statistics are not fixed).
    """
    produced: dict[int, tuple[str, torch.Tensor]] = {}
    found: dict[str, set[str]] = {}
    names = {module: name for name, module in model.named_modules()}

    def after_conv(module: nn.Module, _inputs: object, output: torch.Tensor) -> None:
        produced[id(output)] = (names[module], output)  # the tensor is kept so that its id stays unique

    def before_norm(module: nn.Module, inputs: tuple[torch.Tensor, ...]) -> None:
        source = produced.get(id(inputs[0]))
        partner = source[0] if source is not None and source[1] is inputs[0] else ""
        found.setdefault(names[module], set()).add(partner)

    handles = []
    for module in model.modules():
        if isinstance(module, nn.Conv2d):
            handles.append(module.register_forward_hook(after_conv))
        elif isinstance(module, nn.BatchNorm2d) and not module.training:
            handles.append(module.register_forward_pre_hook(before_norm))
    try:
        run()
    finally:
        for handle in handles:
            handle.remove()
    pairs = [(next(iter(convs)), norm) for norm, convs in found.items() if len(convs) == 1 and "" not in convs]
    uses = [conv for conv, _ in pairs]
    return [(conv, norm) for conv, norm in pairs if uses.count(conv) == 1]


def fold_batchnorms(model: nn.Module, run: Callable[[], object]) -> list[tuple[str, str]]:
    """Fold every BatchNorm that follows a convolution (:func:`conv_batchnorm_pairs`) into it and
    replace the BatchNorm by ``nn.Identity``, in place. Returns the folded (conv, BatchNorm) names.

    The rewrite assumes each such convolution's output feeds only its BatchNorm, as in every
    conv-BN pair of PolarBEV and EfficientNet; :func:`polarbev.inference.optimize` checks the folded
    model against the original on its example inputs.
    """
    pairs = conv_batchnorm_pairs(model, run)
    for conv_name, norm_name in pairs:
        fold_into_conv(model.get_submodule(conv_name), model.get_submodule(norm_name))
        parent_name, _, child = norm_name.rpartition(".")
        setattr(model.get_submodule(parent_name), child, nn.Identity())
    return pairs
