"""One function of fixed-shape CUDA tensors, captured in a CUDA graph and replayed."""

from __future__ import annotations

from collections.abc import Callable

import torch

WARMUP_CALLS = 3
"""Calls on a side stream before capture: they autotune the Triton kernels, pick cuDNN algorithms
and (under ``torch.compile``) compile, none of which may happen during capture."""


class CapturedCall:
    """``function(*inputs)`` recorded once in a ``torch.cuda.CUDAGraph`` for the shapes, dtypes and
    devices of ``example_inputs``, then replayed.

    Calling it copies the arguments into the graph's static input buffers (any device and dtype
    that ``Tensor.copy_`` converts from), replays the graph and returns its static outputs: the
    same tensors every call, overwritten by the next call. ``function`` must return a tuple of
    tensors and must not synchronise with the host. ``capture_error_mode`` is
    ``torch.cuda.graph``'s: ``"relaxed"`` lets the function query CUDA events while it is captured
    (an AOTInductor model checks that its previous run has finished).
    """

    def __init__(
        self,
        function: Callable[..., tuple[torch.Tensor, ...]],
        example_inputs: tuple[torch.Tensor, ...],
        capture_error_mode: str = "global",
    ):
        self.inputs = tuple(tensor.clone() for tensor in example_inputs)
        side = torch.cuda.Stream(self.inputs[0].device)
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(WARMUP_CALLS):
                function(*self.inputs)
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph, capture_error_mode=capture_error_mode):
            self.outputs = function(*self.inputs)

    def __call__(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        for static, tensor in zip(self.inputs, inputs, strict=True):
            static.copy_(tensor)
        self.graph.replay()
        return self.outputs


def graph_ms(function: Callable[..., tuple[torch.Tensor, ...]], inputs: tuple[torch.Tensor, ...]) -> float:
    """Device milliseconds of ``function(*inputs)`` captured in a CUDA graph: the median replay time
    (``triton.testing.do_bench``), without the host's launch work."""
    from triton.testing import do_bench

    captured = CapturedCall(function, inputs)
    return float(do_bench(captured.graph.replay, warmup=25, rep=200, return_mode="median"))
