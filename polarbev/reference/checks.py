"""Argument checks shared by every implementation of the fused ops (reference, kernels, fake).

Each op's ``check_*_inputs`` (beside its reference) calls these; a failure is a
:class:`polarbev.errors.InputValueError` (a ``ValueError``, for a wrong dtype or device too: the
ops' documented contract) that names the op, the argument, the expected shape and the one received, e.g.
``polar_sample: heights must be (B, P) = (2, 4000), got (1, 4000)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from polarbev.errors import InputValueError

Dimension = tuple[str, int | None]
"""One axis of an expected shape: its letter and its required size (None: any size, which the check learns)."""


def _describe(tensor: object) -> str:
    return str(tuple(tensor.shape)) if isinstance(tensor, torch.Tensor) else type(tensor).__name__


def expect_floating(op: str, name: str, tensor: object) -> torch.Tensor:
    """``tensor`` itself if it is a floating-point tensor; else a ``ValueError`` naming ``op`` and ``name``."""
    if not isinstance(tensor, torch.Tensor):
        raise InputValueError(f"{op}: {name} must be a tensor, got {type(tensor).__name__}")
    if not tensor.is_floating_point():
        raise InputValueError(f"{op}: {name} must be floating point, got {tensor.dtype}")
    return tensor


def expect_shape(op: str, name: str, tensor: object, dims: Sequence[Dimension]) -> tuple[int, ...]:
    """Check that ``tensor`` is a floating-point tensor of shape ``dims``; returns its shape.

    Args:
        op: the op's name, for the message.
        name: the argument's name, for the message.
        tensor: the argument.
        dims: per axis its letter and its size, or None where any size goes.
    """
    return _expect_sizes(op, name, expect_floating(op, name, tensor), dims)


def expect_index_shape(
    op: str, name: str, tensor: object, dims: Sequence[Dimension], dtype: torch.dtype = torch.int32
) -> tuple[int, ...]:
    """Check that ``tensor`` is a tensor of the integer ``dtype`` and of shape ``dims`` (as in :func:`expect_shape`);
    returns its shape."""
    if not isinstance(tensor, torch.Tensor):
        raise InputValueError(f"{op}: {name} must be a tensor, got {type(tensor).__name__}")
    if tensor.dtype != dtype:
        raise InputValueError(f"{op}: {name} must be {str(dtype).removeprefix('torch.')}, got {tensor.dtype}")
    return _expect_sizes(op, name, tensor, dims)


def _expect_sizes(op: str, name: str, tensor: torch.Tensor, dims: Sequence[Dimension]) -> tuple[int, ...]:
    """``tensor``'s shape if it fits ``dims``; else a ``ValueError`` naming the expected shape and the one received."""
    sizes = tuple(tensor.shape)
    fits = len(sizes) == len(dims) and all(
        size is None or got == size for got, (_, size) in zip(sizes, dims, strict=False)
    )
    if not fits:
        letters = ", ".join(letter for letter, _ in dims)
        known = ", ".join("?" if size is None else str(size) for _, size in dims)
        expected = f"({letters})" if all(size is None for _, size in dims) else f"({letters}) = ({known})"
        raise InputValueError(f"{op}: {name} must be {expected}, got {_describe(tensor)}")
    return sizes


def expect_same_device(op: str, reference: tuple[str, torch.Tensor], *others: tuple[str, torch.Tensor | None]) -> None:
    """Check that every named tensor in ``others`` (None skipped) is on the device of ``reference``."""
    reference_name, reference_tensor = reference
    for name, tensor in others:
        if tensor is not None and tensor.device != reference_tensor.device:
            raise InputValueError(
                f"{op}: {name} must be on {reference_name}'s device {reference_tensor.device}, got {tensor.device}"
            )


def expect_size_pair(op: str, name: str, value: object, letters: str = "H, W") -> tuple[int, int]:
    """``value`` as a pair of positive integers (height, width by default; ``letters`` names them in the
    message); else a ``ValueError``."""
    try:
        first, second = (int(size) for size in value)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise InputValueError(f"{op}: {name} must be ({letters}), two positive integers, got {value!r}") from None
    if first <= 0 or second <= 0:
        raise InputValueError(f"{op}: {name} must be ({letters}), two positive integers, got {value!r}")
    return first, second
