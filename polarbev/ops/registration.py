"""How a fused op's forward is registered with ``torch.library``."""

from __future__ import annotations

from collections.abc import Callable

import torch

from polarbev.kernels import interpreting


def forward_op(name: str) -> Callable[[Callable], torch.library.CustomOpDef]:
    """The decorator registering the forward ``name`` (``"polarbev::<op>"``, no mutated arguments).

    ``torch.library.triton_op``: ``torch.compile`` and AOTInductor trace into the implementation and
    compile its Triton kernels (launched through ``torch.library.wrap_triton``) into their own output,
    so that a compiled model or an AOTInductor package never calls back into Python for the op;
    ``torch.export`` keeps the op as one node. When ``TRITON_INTERPRET=1`` is set as polarbev imports,
    the kernels are interpreted functions, which no tracer can record: the forward is then a
    ``torch.library.custom_op``, which the tracers treat as opaque. Either way the op gets its
    explicit fake implementation and autograd formula from the op's module.
    """
    if interpreting():
        return torch.library.custom_op(name, mutates_args=())
    return torch.library.triton_op(name, mutates_args=())
